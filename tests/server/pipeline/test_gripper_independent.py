"""Gripper width on finger tags rendered independently of the stage (synth.finger_tags):
UMI's lens from its own gopro_intrinsics.json, UMI's 16 mm tags, 960x720 H.264."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from server.pipeline.gripper import (
    CALIBRATION_CLIP,
    RANGE,
    WIDTH_JSON,
    WIDTH_NPZ,
    GripperError,
    _pose,
    _undistort,
    fisheye_for,
    load_config,
    run_gripper,
)
from server.pipeline.video import probe_chapters
from synth.finger_tags import MARKER_M, KB4Lens, finger_frames, render_clip

SIZE = (960, 720)
CLOSED, OPEN = 0.025, 0.09  # tag-to-tag distance of the calibration clip
PADS = (0.0, 0.065)  # the gripper's own width there (between its finger pads)


def _umi_config(shared_data, directory):
    directory.mkdir(parents=True)
    shutil.copy(shared_data / "umi" / "aruco_config.yaml", directory / "aruco_config.yaml")
    shutil.copy(
        shared_data / "umi" / "gopro_intrinsics_2_7k.json", directory / "gopro_intrinsics.json"
    )
    return directory


@pytest.fixture(scope="module")
def lens(shared_data) -> KB4Lens:
    intrinsics = json.loads((shared_data / "umi" / "gopro_intrinsics_2_7k.json").read_text())
    return KB4Lens.from_openicc(intrinsics, SIZE)


@pytest.fixture(scope="module")
def hard_clip(tmp_path_factory, lens):
    """36 frames across the gripper's range, down to near the lower edge of the view."""
    clip = tmp_path_factory.mktemp("hard") / "GX010001.MP4"
    truth = render_clip(clip, finger_frames(36, seed=21), lens, seed=5, supersample=4)
    return probe_chapters([clip]), truth


def _fit(measured, truth):
    ok = np.isfinite(measured)
    error = np.abs(measured - truth)[ok]
    return ok.mean(), np.polyfit(truth[ok], measured[ok], 1)[0], np.median(error), error.max()


def test_the_renders_lens_is_umis_and_their_truth_is_exact(shared_data, lens):
    """The renderer's own KB4 matches OpenCV's fisheye model with the stage's scaling, and
    the true corners through the stage's undistortion and pose give the true width."""
    intrinsics = json.loads((shared_data / "umi" / "gopro_intrinsics_2_7k.json").read_text())
    cam = fisheye_for(intrinsics, SIZE)
    pts = np.random.default_rng(0).uniform([-0.1, -0.1, 0.05], [0.1, 0.15, 0.09], (40, 3))
    ref, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                       cam.K, cam.D)  # fmt: skip
    assert np.abs(lens.project(pts) - ref.reshape(-1, 2)).max() < 1e-9
    rays = lens.rays(*lens.project(pts).T)
    assert np.abs(rays - pts / np.linalg.norm(pts, axis=1, keepdims=True)).max() < 1e-9
    s = MARKER_M / 2
    square = np.array([[-s, -s], [s, -s], [s, s], [-s, s]])
    for frame in finger_frames(10, seed=3):
        centres = {}
        for tag in frame.tags:
            corners = lens.project(tag.centre + square @ tag.rotation[:, :2].T)
            centres[tag.marker_id] = _pose(_undistort(corners, cam), MARKER_M)
        assert centres[1][0] - centres[0][0] == pytest.approx(frame.width_m, abs=1e-9)


def test_raw_width_on_independent_renders(shared_data, tmp_path, hard_clip):
    chapters, truth = hard_clip
    config = load_config(_umi_config(shared_data, tmp_path / "config"))
    summary = run_gripper(chapters, config, tmp_path / "derived")
    seen, slope, median, worst = _fit(np.load(tmp_path / "derived" / WIDTH_NPZ)["width_m"], truth)
    assert seen >= 0.9
    assert abs(slope - 1) < 0.005 and median < 0.0003 and worst < 0.0015
    saved = json.loads((tmp_path / "derived" / WIDTH_JSON).read_text())
    assert saved["calibrated"] is False and not summary.calibrated
    assert "raw tag-to-tag distance" in saved["width_meaning"]


def test_calibrated_width_on_independent_renders(shared_data, tmp_path, lens, hard_clip):
    """A calibration clip (closed, open) and the gripper's own widths there: the widths come
    out as the gripper's own (25 mm less than the tag distance here)."""
    chapters, truth = hard_clip
    directory = _umi_config(shared_data, tmp_path / "config")
    frames = finger_frames(6, 31, widths_m=(CLOSED, CLOSED))
    frames += finger_frames(6, 32, widths_m=(OPEN, OPEN))
    render_clip(directory / CALIBRATION_CLIP, frames, lens, seed=6, supersample=4)
    (directory / RANGE).write_text(
        json.dumps({"actual_min_width": PADS[0], "actual_max_width": PADS[1]})
    )
    summary = run_gripper(chapters, load_config(directory), tmp_path / "derived")
    assert summary.calibrated and summary.calibration_source == f"{CALIBRATION_CLIP} + {RANGE}"
    assert summary.calibration.min_width == pytest.approx(CLOSED, abs=0.0003)
    assert summary.calibration.max_width == pytest.approx(OPEN, abs=0.0003)
    pads = PADS[0] + (truth - CLOSED) * (PADS[1] - PADS[0]) / (OPEN - CLOSED)
    widths = np.load(tmp_path / "derived" / WIDTH_NPZ)["width_m"]
    seen, slope, median, worst = _fit(widths, pads)
    assert seen >= 0.9
    assert abs(slope - 1) < 0.005 and median < 0.0003 and worst < 0.0015
    assert "calibrated" in summary.width_meaning and "0.0-65.0 mm" in summary.width_meaning


def test_a_range_file_without_measured_widths_needs_the_clip(shared_data, tmp_path, hard_clip):
    directory = _umi_config(shared_data, tmp_path / "config")
    (directory / RANGE).write_text(json.dumps({"actual_min_width": 0.0}))
    with pytest.raises(GripperError, match="no min_width/max_width"):
        run_gripper(hard_clip[0], load_config(directory), tmp_path / "derived")
    assert not (tmp_path / "derived" / WIDTH_JSON).exists()  # nothing half-written
