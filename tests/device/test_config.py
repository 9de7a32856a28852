"""Configuration: TOML + environment; a wrong file fails with one line naming the field."""

from __future__ import annotations

import tomllib

import pytest
from typer.testing import CliRunner

from device.camera_list import CameraInfo, FormatInfo, config_skeleton
from device.cli import app
from device.config import ConfigError, load_config

GOOD = """\
device_id = "pi-ab12"
data_dir = "{data}"
[pins]
button = 5
[thresholds]
long_press_s = 2.5
segment_bytes = "512MiB"
[[cameras]]
name = "tactile_left"
source = "v4l2"
device = "/dev/v4l/by-path/platform-xhci-hcd.0-usb-0:1:1.0-video-index0"
[[cameras]]
name = "sync"
source = "picamera2"
exposure_us = 2000
"""


def test_good_config_loads_with_defaults(tmp_path):
    path = tmp_path / "device.toml"
    path.write_text(GOOD.format(data=tmp_path))
    config = load_config(path)
    assert config.device_id == "pi-ab12" and config.pins.button == 5 and config.pins.led == 27
    assert config.thresholds.segment_bytes == 512 << 20 and config.thresholds.long_press_s == 2.5
    assert [c.topic for c in config.cameras] == ["/tactile/left/image", "/sync/image"]
    assert config.status_path == tmp_path / ".recorder-status.json"


def test_environment_overrides_the_file(tmp_path, monkeypatch):
    path = tmp_path / "device.toml"
    path.write_text(GOOD.format(data=tmp_path))
    monkeypatch.setenv("VITAMIN_DEVICE_THRESHOLDS__LONG_PRESS_S", "1.5")
    monkeypatch.setenv("VITAMIN_DEVICE_CONFIG", str(path))
    config = load_config()
    assert config.thresholds.long_press_s == 1.5 and config.thresholds.segment_bytes == 512 << 20


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (("long_press_s = 2.5", "long_press_s = -1"), "thresholds.long_press_s"),
        (("long_press_s = 2.5", "long_pres_s = 2"), "thresholds.long_pres_s"),
        (('source = "picamera2"', 'source = "webcam"'), "cameras.1.source"),
        (
            (
                'device = "/dev/v4l/by-path/platform-xhci-hcd.0-usb-0:1:1.0-video-index0"',
                'device = "/dev/video0"',
            ),
            "cameras.0.device",
        ),
        (('device_id = "pi-ab12"', 'device_id = "../etc"'), "device_id"),
        (('segment_bytes = "512MiB"', 'segment_bytes = "lots"'), "thresholds.segment_bytes"),
    ],
)
def test_bad_config_names_the_field(tmp_path, change, field):
    path = tmp_path / "device.toml"
    path.write_text(GOOD.format(data=tmp_path).replace(*change))
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    message = str(exc.value)
    assert "\n" not in message and f": {field}:" in message and str(path) in message


def test_record_with_bad_config_exits_with_one_line(tmp_path):
    path = tmp_path / "device.toml"
    path.write_text(GOOD.format(data=tmp_path).replace("button = 5", "button = [5]"))
    result = CliRunner().invoke(app, ["record", "-c", str(path)])
    assert result.exit_code == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "pins.button" in lines[0]
    broken = tmp_path / "broken.toml"
    broken.write_text("device_id = ")
    result = CliRunner().invoke(app, ["status", "-c", str(broken)])
    assert result.exit_code == 1 and "not valid TOML" in result.stderr


def test_skeleton_from_listed_cameras_is_a_valid_config(tmp_path):
    cams = [
        CameraInfo(
            stable_path=f"/dev/v4l/by-path/platform-xhci-hcd.0-usb-0:{i}:1.0-video-index0",
            device_node=f"/dev/video{2 * i}",
            card="Fin camera",
            formats=[FormatInfo(pixel_format="MJPEG", width=640, height=480, fps=[30.0])],
        )
        for i in (1, 2)
    ]
    text = config_skeleton(cams, device_id="pi-ab12")
    path = tmp_path / "device.toml"
    path.write_text(text.replace("/var/lib/vitamin/sessions", str(tmp_path)))
    config = load_config(path)
    assert [(c.name, c.device) for c in config.cameras] == [
        ("tactile_left", cams[0].stable_path),
        ("tactile_right", cams[1].stable_path),
    ]
    assert "sync" in text and tomllib.loads(text)["pins"]["led"] == 27


def test_cameras_command_writes_skeleton_and_refuses_overwrite(tmp_path):
    target = tmp_path / "device.toml"
    result = CliRunner().invoke(app, ["cameras", "--write-config", str(target)])
    assert result.exit_code == 0 and target.exists()
    result = CliRunner().invoke(app, ["cameras", "--write-config", str(target)])
    assert result.exit_code == 1 and "exists" in result.stderr
