"""`vitamin-device calibrate-latency` on synthetic cameras that film the Pi's marker screen
with a known lag: real JPEG frames, real ArUco detection, the real CLI and config file,
then the real recorder writing the calibrated offsets into the manifest."""

from __future__ import annotations

import dataclasses
import os
import tomllib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from device.calibrate import (
    FramebufferScreen,
    VirtualScreen,
    film,
    observations,
    schedule_for,
    set_latencies,
)
from device.cli import app
from device.config import ConfigError, load_config, parse_config
from device.latency_fit import MIN_BLENDS, CalibrationError, fit_offset
from device.session import stream_info
from device.sources.base import SourceError
from shared.clock import SessionClock
from shared.manifest import read_manifest
from shared.sync_markers import render_screen

SIZE = 'width = 160\nheight = 120\nsource = "synthetic"\n'
HEAD = """# the lab's gripper
device_id = "test-pi"
data_dir = "{data}"
start_session_at_boot = false

[thresholds]
long_press_s = 0.6
debounce_s = 0.02
free_space_floor = 0
free_space_warn = 0
"""


def camera_table(name: str, *lines: str) -> str:
    return f'\n[[cameras]]\nname = "{name}"\n{SIZE}' + "".join(f"{line}\n" for line in lines)


def write_config(tmp_path: Path, *tables: str) -> Path:
    path = tmp_path / "device.toml"
    path.write_text(
        HEAD.format(data=tmp_path / "data")
        + "".join(tables)
        + '\n[server]\nurl = "http://127.0.0.1:9"\ntoken = "vtm_secret"  # keep me\n'
    )
    path.chmod(0o600)
    return path


def latencies(path: Path) -> dict[str, int | None]:
    cameras = tomllib.loads(path.read_text())["cameras"]
    return {c["name"]: c.get("latency_ns") for c in cameras}


def test_known_latencies_are_recovered_relative_to_the_sync_camera_and_recorded(
    tmp_path, rig_factory, wait_for
):
    """True lags: sync 2 ms, tactile_left 9.3 ms, tactile_right 2 ms; the screen's draw
    times are the Pi's. Stored relative to the sync camera: 7.3 ms and 0."""
    path = write_config(
        tmp_path,
        camera_table("sync", 'pattern = "sync"', "exposure_us = 15000",
                     "synthetic_latency_ns = 2000000"),
        camera_table("tactile_left", 'pattern = "sync"', "exposure_us = 20000",
                     "synthetic_latency_ns = 9300000", "latency_ns = 123  # an old value"),
        camera_table("tactile_right", 'pattern = "sync"', "exposure_us = 12000",
                     "synthetic_latency_ns = 2000000"),
    )  # fmt: skip
    before = path.read_text().splitlines()
    result = CliRunner().invoke(
        app, ["calibrate-latency", "-c", str(path), "--seconds", "10", "--yes"]
    )
    assert result.exit_code == 0, result.output
    assert "tactile_left" in result.stdout and "sd ms" in result.stdout
    got = latencies(path)
    assert got["sync"] is None  # the reference keeps its own (none: 0)
    assert abs(got["tactile_left"] - 7_300_000) < 500_000, got
    assert abs(got["tactile_right"]) < 500_000, got
    after = path.read_text().splitlines()
    changed = [line for line in after if line not in before]
    assert len(changed) == 2 and all(c.startswith("latency_ns = ") for c in changed), changed
    assert [line for line in before if line not in after] == ["latency_ns = 123  # an old value"]
    assert os.stat(path).st_mode & 0o777 == 0o600  # it holds the server token

    config = load_config(path)
    rig = rig_factory(config)
    rig.recorder.start()
    rig.press()
    wait_for(lambda: rig.frames("tactile_left") >= 5, what="frames")
    session_dir = rig.recorder.session.dir
    rig.long_press()
    wait_for(lambda: rig.recorder.finished, what="session end")
    streams = {s.name: s for s in read_manifest(session_dir).streams}
    assert streams["tactile_left"].latency_ns == got["tactile_left"]
    assert streams["tactile_right"].latency_ns == got["tactile_right"]
    assert streams["sync"].latency_ns == 0


def test_a_camera_that_sees_no_marker_is_refused_and_the_config_kept(tmp_path):
    path = write_config(
        tmp_path,
        camera_table("sync", 'pattern = "sync"', "exposure_us = 15000"),
        camera_table("tactile_left", 'pattern = "moving"'),  # covered: the room, no screen
    )
    before = path.read_bytes()
    result = CliRunner().invoke(
        app, ["calibrate-latency", "-c", str(path), "--seconds", "8"], input="\n\n"
    )
    assert result.exit_code == 1
    assert "tactile_left: open its finger and point it at the screen" in result.output
    assert "tactile_left: saw no marker in" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert path.read_bytes() == before


@pytest.fixture(scope="module")
def unknown_exposure_film():
    """One camera without an exposure in its config (the synthetic one exposes its whole
    frame period), 4 ms late, filmed once: (camera, observations, what the screen showed)."""
    camera = parse_config(
        {"cameras": [{"name": "tactile_right", "source": "synthetic", "pattern": "sync",
                      "width": 160, "height": 120, "synthetic_latency_ns": 4_000_000}]}
    ).cameras[0]  # fmt: skip
    frames, shown = film(camera, VirtualScreen(), schedule_for(0, 8.0), SessionClock.start())
    return camera, observations(camera, frames), shown


def test_unknown_exposure_is_fitted_and_the_offset_gives_the_true_mid_exposure(
    unknown_exposure_film,
):
    """The offset takes the model's mid-exposure (the timestamp itself, for exposure-start
    stamps and no exposure) to the true one, half a frame later."""
    camera, obs, shown = unknown_exposure_film
    fit = fit_offset(obs, shown.change_ns, shown.ids)
    period = 1e9 / camera.fps
    assert not fit.exposure_known
    assert abs(fit.exposure_ns - period) < 1_500_000, fit
    assert abs(fit.offset_ns - (4_000_000 - period / 2)) < 500_000, fit
    # what the pipeline computes, t + offset(model) - latency, is the true mid-exposure
    info = stream_info(camera).model_copy(update={"latency_ns": round(fit.offset_ns)})
    assert abs(info.mid_exposure_offset_ns() - (period / 2 - 4_000_000)) < 500_000


def test_a_camera_response_curve_is_measured_and_does_not_bias_the_offset(
    unknown_exposure_film,
):
    """The same frames as an sRGB-like camera encodes them (code = 255 (light) ** (1/2.2))."""
    camera, obs, shown = unknown_exposure_film
    encoded = 255 * (obs.images / 255.0) ** (1 / 2.2)
    fit = fit_offset(dataclasses.replace(obs, images=encoded), shown.change_ns, shown.ids)
    assert abs(fit.gamma - 2.2) < 0.3, fit
    assert abs(fit.offset_ns - (4_000_000 - 1e9 / camera.fps / 2)) < 500_000, fit


def test_blends_a_screen_sweep_would_bend_are_left_out(unknown_exposure_film):
    """A change that takes `sweep_ns` to cross the marker (a screen's scan-out) is linear in
    a frame's exposure only while the whole sweep lies inside it: the blends nearer 0 or 1
    are dropped, and a sweep longer than the exposure leaves none (the code path; the
    synthetic screen itself changes all at once)."""
    _, obs, shown = unknown_exposure_film
    whole = fit_offset(obs, shown.change_ns, shown.ids)
    swept = fit_offset(obs, shown.change_ns, shown.ids, sweep_ns=8e6)
    assert MIN_BLENDS <= swept.blends < whole.blends
    assert abs(swept.offset_ns - whole.offset_ns) < 500_000
    with pytest.raises(CalibrationError, match="whole sweep"):
        fit_offset(obs, shown.change_ns, shown.ids, "tactile_right", sweep_ns=40e6)


def test_a_config_without_the_camera_table_is_refused_unchanged(tmp_path):
    path = tmp_path / "device.toml"
    path.write_text('cameras = [{name = "sync", source = "synthetic"}]\n')
    with pytest.raises(ConfigError, match="no \\[\\[cameras\\]\\] table with name = 'sync'"):
        set_latencies(path, {"sync": 5})
    assert path.read_text() == 'cameras = [{name = "sync", source = "synthetic"}]\n'


def test_the_framebuffer_screen_draws_the_layout_and_needs_a_vertical_blank(tmp_path):
    """A file in the framebuffer's place (its sysfs geometry beside it): the marker lands
    in its box as XRGB8888, and without a vertical-blank wait the screen refuses to play."""
    sysfs = tmp_path / "sys" / "fb0"
    sysfs.mkdir(parents=True)
    for name, value in {
        "virtual_size": "320,240",
        "bits_per_pixel": "32",
        "stride": "1280",
    }.items():
        (sysfs / name).write_text(value + "\n")
    fb = tmp_path / "fb0"
    fb.write_bytes(bytes(1280 * 240))
    screen = FramebufferScreen(fb, sysfs=tmp_path / "sys")
    screen.clear()
    screen.show(screen.rendered(123))
    pixels = np.frombuffer(fb.read_bytes(), np.uint8).reshape(240, 320, 4)
    expected = render_screen(123, False, screen.module, field=False)
    y0, x0 = (240 - expected.shape[0]) // 2, (320 - expected.shape[1]) // 2
    box = pixels[y0 : y0 + expected.shape[0], x0 : x0 + expected.shape[1], :3]
    assert np.array_equal(box, np.repeat(expected[..., None], 3, axis=2))
    assert (pixels[:y0, :, :3] == 255).all()  # white around it
    with pytest.raises(SourceError, match="no vertical-blank wait"):
        screen.play(schedule_for(0, 3.0), 0, SessionClock.start())
