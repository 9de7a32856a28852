"""GoPro IMU from the real HERO5 file's GPMF track."""

from __future__ import annotations

import json

import numpy as np
import pytest

from server.pipeline.imu import (
    IMU_JSON,
    IMU_NPZ,
    ImuError,
    gopro_shutter_s,
    orientation_samples,
    run_imu,
)
from server.pipeline.video import probe_chapters

# telemetry-parser 0.3 has wheels for Python 3.11 and 3.12 only; elsewhere the stage skips
pytest.importorskip("telemetry_parser", reason="no telemetry-parser build for this Python")


@pytest.fixture(scope="module")
def hero5(shared_data):
    return shared_data / "gopro" / "karma_hero5.mp4"


def test_imu_from_real_hero5(hero5, tmp_path):
    chapters = probe_chapters([hero5])
    summary = run_imu(chapters, tmp_path)
    data = np.load(tmp_path / IMU_NPZ)
    t, accel, gyro = data["t_s"], data["accel"], data["gyro"]
    assert summary.samples == len(t) > 1000
    assert accel.shape == gyro.shape == (len(t), 3)
    # in the video's time base: starts at 0, ends with the video, increasing
    assert 0 <= t[0] < 0.1
    assert abs(t[-1] - chapters[0].duration_s) < 0.5
    assert np.all(np.diff(t) >= 0)
    # an accelerometer on a drone in flight reads about one g on average
    g = np.linalg.norm(accel.mean(axis=0))
    assert 8.0 < g < 11.5
    # gyro in rad/s: the first GPMF sample is (172, 70, 125) / scale 3755, axes reordered
    expected = np.sort(np.array([172, 70, 125]) / 3755)
    assert np.allclose(np.sort(np.abs(gyro[0])), expected, atol=1e-4)
    assert summary.camera and "HERO5" in summary.camera
    assert json.loads((tmp_path / IMU_JSON).read_text())["samples"] == len(t)


def test_shutter_from_gpmf(hero5):
    shutter = gopro_shutter_s(hero5)
    assert shutter == pytest.approx(0.00487, abs=1e-4)


def test_video_without_telemetry(tmp_path, one_phase):
    clip = next((one_phase.session.session_dir / "raw" / "gopro").iterdir())
    assert gopro_shutter_s(clip) is None
    with pytest.raises(ImuError, match="telemetry"):
        run_imu(probe_chapters([clip]), tmp_path)
    assert not (tmp_path / IMU_NPZ).exists()


def test_camera_orientation_from_cori_groups():
    """The dict shape telemetry-parser gives for CORI (HERO8+; the HERO5 file has none)."""
    quats = [{"w": 32767, "x": 0, "y": 0, "z": 0}, {"w": 23170, "x": 23170, "y": 0, "z": 0}]
    groups = [{"CameraOrientation": {"Data": quats}}, {"CameraOrientation": {"Data": quats}}]
    t, q = orientation_samples(groups, duration_s=2.0)
    assert np.allclose(t, [0.25, 0.75, 1.25, 1.75])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert np.allclose(q[1], [np.sqrt(0.5), np.sqrt(0.5), 0, 0], atol=1e-4)
    empty_t, empty_q = orientation_samples([{"Gyroscope": {}}], duration_s=1.0)
    assert len(empty_t) == 0 and empty_q.shape == (0, 4)


def test_hero5_has_no_camera_orientation(hero5, tmp_path):
    run_imu(probe_chapters([hero5]), tmp_path)
    assert "cori_wxyz" not in np.load(tmp_path / IMU_NPZ)


def test_hero5_gravity_lands_up_in_the_camera_through_umis_imu_extrinsics(hero5, tmp_path):
    """The SLAM stage hands these samples to ORB-SLAM3 with UMI's IMU.T_b_c1 (body axes =
    the raw GPMF order: up, right/left, forward/back). On the Karma's gimbal the camera is
    held level, so the mean specific force, taken into camera axes (x right, y down, z
    forward) through T_b_c1, must point up: -y. Only the gravity axis can be checked this
    way; the signs of the other two axes are not (no camera orientation on a HERO5)."""
    from server.pipeline.slam.settings import SlamSettings, camera_to_body

    run_imu(probe_chapters([hero5]), tmp_path)
    accel = np.load(tmp_path / IMU_NPZ)["accel"]
    R_bc = camera_to_body(SlamSettings())[:3, :3]
    in_camera = R_bc.T @ accel.mean(axis=0)
    assert in_camera[1] < -9.0, in_camera
    assert np.all(np.abs(in_camera[[0, 2]]) < 1.0), in_camera
