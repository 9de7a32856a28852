"""Gripper width from finger markers in a synthetic fisheye clip, with UMI's real config."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from server.pipeline.gripper import (
    TAGS_NPZ,
    WIDTH_JSON,
    WIDTH_NPZ,
    GripperError,
    find_config,
    fisheye_for,
    load_config,
    run_gripper,
)
from server.pipeline.video import probe_chapters
from shared.sync_markers import MarkerSchedule, SyncScreen
from synth.gopro_session import (
    finger_scene,
    render_gopro_clip,
    render_gripper_clip,
    video_rate,
    write_gripper_config,
)

SIZE = (960, 720)


@pytest.fixture()
def config_dir(shared_data, tmp_path):
    d = tmp_path / "data" / "config" / "gripper"
    d.mkdir(parents=True)
    shutil.copy(shared_data / "umi" / "aruco_config.yaml", d / "aruco_config.yaml")
    shutil.copy(shared_data / "umi" / "gopro_intrinsics_2_7k.json", d / "gopro_intrinsics.json")
    return d


def test_intrinsics_scaled_to_the_video(shared_data):
    intr = json.loads((shared_data / "umi" / "gopro_intrinsics_2_7k.json").read_text())
    full = fisheye_for(intr, (2704, 2028))
    small = fisheye_for(intr, (1352, 1014))
    assert full.K[0, 0] == pytest.approx(796.854, abs=1e-3)
    assert small.K[0, 0] == pytest.approx(full.K[0, 0] / 2)
    assert small.K[0, 2] == pytest.approx(full.K[0, 2] / 2)
    assert np.array_equal(small.D, full.D)


def test_width_detected_calibrated_and_interpolated(config_dir, tmp_path):
    config = load_config(config_dir)
    cam = fisheye_for(config.intrinsics, SIZE)
    # calibration clip: fully closed to fully open
    cal = render_gripper_clip(tmp_path / "cal", list(np.linspace(0.02, 0.09, 8)), cam)
    shutil.move(cal[0], config_dir / "calibration.mp4")
    truth = np.linspace(0.03, 0.08, 24)
    hidden = {5: (True, False), 6: (False, True), 14: (True, True), 15: (True, True)}
    clip = render_gripper_clip(tmp_path / "clip", list(truth), cam, hidden=hidden)
    derived = tmp_path / "derived"
    summary = run_gripper(probe_chapters(clip), config, derived)
    data = np.load(derived / WIDTH_NPZ)
    detected = data["detected"]
    assert summary.detection_rate == pytest.approx(22 / 24)
    assert not detected[14] and not detected[15] and detected[5] and detected[6]
    assert summary.calibration_source == "calibration.mp4"
    assert summary.calibration.min_width == pytest.approx(0.02, abs=0.0015)
    assert summary.calibration.max_width == pytest.approx(0.09, abs=0.0015)
    # one finger seen: twice its offset; both: their x distance
    assert np.nanmax(np.abs(data["width_m"] - truth)) < 0.0015
    # missing frames filled by interpolation between their neighbours
    assert np.abs(data["width_interp_m"] - truth).max() < 0.0015
    assert json.loads((derived / WIDTH_JSON).read_text())["frames"] == 24
    # every marker seen, per frame index, for the exports' inpainting: none in 14 and 15
    with np.load(derived / TAGS_NPZ) as tags:
        frame, ids, corners = tags["frame"], tags["tag_id"], tags["corners"]
    counts = np.bincount(frame, minlength=24)
    assert counts[[5, 6, 14, 15]].tolist() == [1, 1, 0, 0]
    assert (np.delete(counts, [5, 6, 14, 15]) == 2).all()
    assert set(ids[frame == 5]) == {1} and set(ids[frame == 6]) == {0}
    assert corners.shape == (42, 4, 2) and np.ptp(corners[:, :, 0], axis=1).min() > 10


def test_config_found_under_the_data_root(config_dir, tmp_path):
    session = tmp_path / "data" / "sessions" / "s1"
    (session / "raw").mkdir(parents=True)
    assert find_config(session).directory == config_dir
    assert find_config(tmp_path / "elsewhere" / "sessions" / "s2") is None


def test_bad_config_is_a_clear_error(config_dir):
    (config_dir / "aruco_config.yaml").write_text("aruco_dict: {predefined: NOT_A_DICT}\n")
    with pytest.raises(GripperError, match="not usable"):
        load_config(config_dir)


def test_synthetic_config_and_a_gopro_clip_with_sync_phase_and_fingers(tmp_path):
    """What the demo films: the sync screen in its phase, the fingers everywhere else."""
    size, t0, stop = (960, 720), 10**18, 10**18 + 3 * 10**9
    cam = write_gripper_config(tmp_path / "config", size, range_m=(0.02, 0.08))
    config = load_config(tmp_path / "config")
    screen = SyncScreen(((t0 + 1_000_000_000, MarkerSchedule.generate(0.6, seed=3)),))

    def width_at(t_ns: int) -> float:
        return 0.03 + 0.045 * (t_ns - t0) / (stop - t0)  # opening steadily

    clip = tmp_path / "GX010001.MP4"
    render_gopro_clip(screen, clip, offset_ns=t0, session_stop_ns=stop, drift_ppm=0.0,
                      size=size, scene=finger_scene(cam, width_at))  # fmt: skip
    summary = run_gripper(probe_chapters([clip]), config, tmp_path / "derived")
    data = np.load(tmp_path / "derived" / WIDTH_NPZ)
    t_ns = t0 + np.arange(len(data["detected"])) / float(video_rate(59.94)) * 1e9
    in_phase = (t_ns >= t0 + 0.7e9) & (t_ns < t0 + 1.9e9)  # the phase with its 0.3 s margin
    assert np.array_equal(data["detected"], ~in_phase)  # fingers seen exactly outside it
    truth = np.array([width_at(int(t)) for t in t_ns])
    error = np.abs(data["width_m"] - truth)[~in_phase]
    assert np.median(error) < 0.0007 and error.max() < 0.002  # 180 frames: a wider tail
    assert summary.calibration_source == "calibration.mp4"
    assert summary.calibration.min_width == pytest.approx(0.02, abs=0.0015)
    assert summary.calibration.max_width == pytest.approx(0.08, abs=0.0015)
