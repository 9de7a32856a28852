"""--format umi: the store opens as UMI's training code opens it, with the values it should
hold, every chunk present, and the codec config UMI's codec class accepts."""

from __future__ import annotations

import json
import shutil
import zipfile

import av
import cv2
import numpy as np
import pytest
from imagecodecs.numcodecs import Jpegxl as ImagecodecsJpegxl
from scipy.spatial.transform import Rotation

from server.exports.errors import ExportError
from server.exports.jpegxl import UMI_PARAMETERS
from server.exports.replay_buffer import verify
from server.pipeline.video import probe_chapters, session_gopro_files
from synth.processed_session import true_camera_pose, true_width_m

from .conftest import OPTIONS
from .umi_reader import UmiJpegXl, load_into_memory, sample, sampler_indices

# episode 0: frames 480-629; episode 1: 690-958 with 700-719 lost, so its first tracked
# run (10 frames) is dropped; episode 2 is invalid
EPISODES = [(480, 629), (720, 958)]
UMI_GRIPPER_PX = [(1352, 1730), (1100, 1700), (650, 1500), (0, 1350), (0, 2028), (1352, 2704)]


@pytest.fixture(scope="module")
def store(exports):
    return load_into_memory(exports["umi"].path)


def test_keys_dtypes_shapes_and_episode_ends(store):
    data, meta = store["data"], store["meta"]
    n = sum(b - a + 1 for a, b in EPISODES)
    assert list(meta["episode_ends"][:]) == [150, n]
    assert meta["episode_ends"].dtype == np.int64
    want = {
        "robot0_eef_pos": ((n, 3), np.float32),
        "robot0_eef_rot_axis_angle": ((n, 3), np.float32),
        "robot0_gripper_width": ((n, 1), np.float32),
        "robot0_demo_start_pose": ((n, 6), np.float64),
        "robot0_demo_end_pose": ((n, 6), np.float64),
        "camera0_rgb": ((n, 96, 96, 3), np.uint8),
        "camera0_left_tactile": ((n, 64, 64, 3), np.uint8),
        "camera0_right_tactile": ((n, 64, 64, 3), np.uint8),
    }
    assert {k: (a.shape, a.dtype) for k, a in data.arrays()} == want
    for key in ("camera0_rgb", "camera0_left_tactile", "camera0_right_tactile"):
        assert data[key].chunks == (1, *data[key].shape[1:])
        assert isinstance(data[key].compressor, UmiJpegXl)
    assert data["robot0_eef_pos"].compressor is None
    assert data["robot0_eef_pos"].chunks == (150, 3)  # UMI: its first episode's length


def test_codec_config_is_umi_s(exports):
    with zipfile.ZipFile(exports["umi"].path) as z:
        zarray = json.loads(z.read("data/camera0_rgb/.zarray"))
    assert zarray["zarr_format"] == 2
    cfg = zarray["compressor"]
    assert set(cfg) == {"id", *UMI_PARAMETERS}
    assert cfg["id"] == "imagecodecs_jpegxl" and cfg["level"] == 99
    assert cfg["lossless"] is False and cfg["numthreads"] == 1
    UmiJpegXl(**{k: v for k, v in cfg.items() if k != "id"})  # what numcodecs does on open


def test_imagecodecs_own_class_would_break_umi_s_loader():
    cfg = ImagecodecsJpegxl(level=99).get_config()
    cfg.pop("id")
    assert {"bitspersample", "squeeze"} <= set(cfg)
    with pytest.raises(TypeError):
        UmiJpegXl(**cfg)


def _tcp_truth(t_s: np.ndarray) -> np.ndarray:
    pos, rotvec = true_camera_pose(t_s)
    rot = Rotation.from_rotvec(rotvec)
    return np.concatenate([pos + rot.apply(OPTIONS.cam_to_tcp_m), rotvec], axis=1)


def test_poses_and_widths_are_the_truth(store, processed):
    data = store["data"]
    frames = np.concatenate([np.arange(a, b + 1) for a, b in EPISODES])
    t = processed.frame_t_s[frames]
    tcp = _tcp_truth(t)
    assert np.abs(data["robot0_eef_pos"][:] - tcp[:, :3]).max() < 1e-5
    got = Rotation.from_rotvec(data["robot0_eef_rot_axis_angle"][:])
    assert (got.inv() * Rotation.from_rotvec(tcp[:, 3:])).magnitude().max() < 1e-5
    error = np.abs(data["robot0_gripper_width"][:, 0] - true_width_m(t))
    assert error[frames % 2 == 0].max() < 1e-6  # detected frames: the measured width
    assert error.max() < 1e-3  # the others: interpolated (across the gap after episode 0)
    start, end = data["robot0_demo_start_pose"][:], data["robot0_demo_end_pose"][:]
    first_tracked = _tcp_truth(processed.frame_t_s[[480, 690]])  # episode 1: before the gap
    last = _tcp_truth(processed.frame_t_s[[629, 958]])
    assert np.abs(start[[0, 200]] - first_tracked).max() < 1e-6
    assert np.abs(end[[0, 200]] - last).max() < 1e-6


def _umi_image(frame_rgb: np.ndarray, size: int) -> np.ndarray:
    """UMI's 07 pipeline on one frame: gripper mask in 2.7K coordinates, crop, resize."""
    h, w = frame_rgb.shape[:2]
    img = frame_rgb.copy()
    for side in (1, -1):
        px = np.array(UMI_GRIPPER_PX, np.float64)
        canon = (px - [1352, 1014]) / 2028 * [side, 1]
        pts = np.round(canon * h + [w / 2, h / 2]).astype(np.int32)
        cv2.fillPoly(img, [pts], (0, 0, 0))
    x0 = (w - h) // 2
    return cv2.resize(img[:, x0 : x0 + h], (size, size), interpolation=cv2.INTER_AREA)


def test_images_are_the_gopro_frames_through_umi_s_pipeline(store, processed):
    chapters = probe_chapters(session_gopro_files(processed.session_dir / "raw"))
    want = {}
    with av.open(str(chapters[0].path)) as c:
        for i, frame in enumerate(c.decode(video=0)):
            if i in (480, 629):
                want[i] = _umi_image(frame.to_ndarray(format="rgb24"), 96)
            if i > 629:
                break
    rgb = store["data"]["camera0_rgb"]
    for step, i in ((0, 480), (149, 629)):
        diff = np.abs(rgb[step].astype(int) - want[i].astype(int))
        assert diff.mean() < 2.0, (step, diff.mean())
    assert rgb[0][-1, 0].max() == 0  # bottom corners: the gripper mask
    left = store["data"]["camera0_left_tactile"][10].reshape(-1, 3).mean(0)
    right = store["data"]["camera0_right_tactile"][10].reshape(-1, 3).mean(0)
    assert left[0] > 150 and left[2] < 30  # the synthetic left finger is red
    assert right[2] > 150 and right[0] < 30  # the right one blue


def test_a_training_window_samples_as_umi_s_sampler_does(store):
    ends = store["meta"]["episode_ends"][:]
    indices = sampler_indices(ends)
    assert indices and all(c + 45 < e for c, _, e in indices)
    for current, start, end in (indices[0], indices[len(indices) // 2], indices[-1]):
        s = sample(store, current, start, end)
        assert s["camera0_rgb"].shape == (2, 96, 96, 3)
        assert s["robot0_eef_pos"].shape == (2, 3)
        assert s["action"].shape == (16, 7)
        pos = store["data"]["robot0_eef_pos"]
        assert np.allclose(s["robot0_eef_pos"][-1], pos[current], atol=1e-6)
        assert np.allclose(s["action"][-1, :3], pos[current + 45])


def test_a_missing_chunk_is_found(exports, tmp_path):
    broken = tmp_path / "broken.zarr.zip"
    with zipfile.ZipFile(exports["umi"].path) as src, zipfile.ZipFile(broken, "w") as dst:
        for item in src.infolist():
            if item.filename != "data/camera0_rgb/7.0.0.0":
                dst.writestr(item, src.read(item))
    with pytest.raises(ExportError, match="data/camera0_rgb: 1 chunks missing"):
        verify(broken)
    shutil.copy(exports["umi"].path, tmp_path / "ok.zarr.zip")
    verify(tmp_path / "ok.zarr.zip")


def test_provenance_records_sources(exports, processed):
    prov = json.loads(exports["umi"].provenance_path.read_text())
    assert prov["format"] == "umi" and prov["episodes_choice"] == "valid"
    (s,) = prov["sessions"]
    assert s["session_id"] == processed.session_id
    assert s["stage_versions"]["sync"] >= 1 and s["slam"]["scale_source"] == "imu"
    assert abs(s["sync"]["drift_ppm"] - 40) < 20
    assert [(e["source_episode"], e["frames"]) for e in prov["episodes"]] == [(0, 150), (1, 239)]
    assert any("episode 2" in x for x in prov["left_out"])
    assert any("tracked run of 10 frames" in x for x in prov["left_out"])
    assert prov["stats"]["frames"] == 389
