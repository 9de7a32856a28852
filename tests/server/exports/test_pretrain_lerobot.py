"""--format pretrain (every episode, future index, images only) and --format lerobot (v3.0
files read with pyarrow and PyAV)."""

from __future__ import annotations

import json

import av
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from .umi_reader import load_into_memory


@pytest.fixture(scope="module")
def pretrain(exports):
    return load_into_memory(exports["pretrain"].path)


def test_pretrain_holds_every_episode_without_poses(pretrain):
    data = pretrain["data"]
    ends = pretrain["meta"]["episode_ends"][:]
    # every episode, the invalid one and SLAM's lost frames included
    assert list(np.diff(np.concatenate([[0], ends]))) == [150, 269, 120]
    assert set(data.keys()) == {
        "future_index", "camera0_rgb", "camera0_left_tactile", "camera0_right_tactile"
    }  # fmt: skip
    assert data["camera0_rgb"].shape == (539, 96, 96, 3)
    future = data["future_index"][:]
    assert future.dtype == np.int64
    assert future[0] == 6  # 0.1 s at 59.94 fps
    assert future[149] == 149 and future[144] == 149  # clipped at the episode's end
    assert future[150] == 156


def test_lerobot_layout(exports):
    root = exports["lerobot"].path
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["fps"] == 60 and info["total_episodes"] == 2 and info["total_frames"] == 389
    assert info["features"]["observation.state"]["shape"] == [7]
    assert info["features"]["observation.images.gopro"]["dtype"] == "video"
    assert info["features"]["observation.images.tactile_left"]["shape"] == [64, 64, 3]
    files = ["meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet"]
    for rel in [*files, "data/chunk-000/file-000.parquet"]:
        assert (root / rel).is_file(), rel
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    assert list(tasks.index) == ["ViTaMIn demonstration"] and list(tasks.task_index) == [0]
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert np.array(stats["observation.images.gopro"]["mean"]).shape == (3, 1, 1)


def test_lerobot_data_rows(exports):
    root = exports["lerobot"].path
    umi = load_into_memory(exports["umi"].path)["data"]
    t = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet")
    assert t.num_rows == 389
    state = np.array(t["observation.state"].to_pylist(), np.float32)
    action = np.array(t["action"].to_pylist(), np.float32)
    assert np.allclose(state[:, :3], umi["robot0_eef_pos"][:])
    assert np.allclose(state[:, 6], umi["robot0_gripper_width"][:, 0])
    assert np.allclose(action[:149], state[1:150])  # the next state
    assert np.allclose(action[149], state[149])  # an episode's last frame: its own
    assert t["episode_index"].to_pylist()[149:151] == [0, 1]
    assert t["frame_index"].to_pylist()[149:151] == [149, 0]
    assert t["index"].to_pylist() == list(range(389))
    assert abs(t["timestamp"].to_pylist()[149] - 149 / 60) < 1e-6


def test_lerobot_episodes_and_videos(exports):
    root = exports["lerobot"].path
    eps = pq.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in eps] == [(0, 150), (150, 389)]
    key = "observation.images.gopro"
    assert eps[1][f"videos/{key}/from_timestamp"] == pytest.approx(150 / 60)
    assert eps[1][f"videos/{key}/to_timestamp"] == pytest.approx(389 / 60)
    for camera, side in ((key, 96), ("observation.images.tactile_right", 64)):
        path = root / "videos" / camera / "chunk-000" / "file-000.mp4"
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            times = [float(f.pts * s.time_base) for f in c.decode(s)]
            assert (s.codec_context.width, s.codec_context.height) == (side, side)
        assert len(times) == 389
        assert np.allclose(times, np.arange(389) / 60, atol=1e-6)
