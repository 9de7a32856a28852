"""LeRobot's file rollover: with tiny `data_files_size_in_mb` / `video_files_size_in_mb` and
two files per chunk, every episode past the first opens a new data and video file (a new
chunk every second file), and meta/episodes points each episode to its file and its time
span in it; LeRobot's own loader then reads every frame (with .venv-lerobot). With more than
ten episodes (the session given four times) meta/episodes rolls over too."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
import pytest

from server.exports.lerobot import CAMERA_KEYS, DATA_PATH, EPISODES_PATH, VIDEO_PATH
from server.exports.run import export_sessions

from .conftest import OPTIONS
from .test_lerobot_readback import HAVE_LEROBOT, LEROBOT_PYTHON

TINY = OPTIONS.model_copy(
    update={"data_files_size_in_mb": 0.005, "video_files_size_in_mb": 0.01, "chunks_size": 2}
)


@pytest.fixture(scope="module")
def rolled(processed, tmp_path_factory):
    out = tmp_path_factory.mktemp("rolled") / "lr"
    export_sessions([processed.session_dir], "lerobot", out, episodes="all", options=TINY)
    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    return out, eps.to_pylist()


def test_each_episode_opens_a_new_file(rolled):
    root, eps = rolled
    info = json.loads((root / "meta" / "info.json").read_text())
    assert (info["data_files_size_in_mb"], info["video_files_size_in_mb"]) == (0.005, 0.01)
    assert info["chunks_size"] == 2
    assert len(eps) == 3
    where = [(e["data/chunk_index"], e["data/file_index"]) for e in eps]
    assert where == [(0, 0), (0, 1), (1, 0)]  # the third file starts chunk 1
    files = sorted(p.relative_to(root).as_posix() for p in (root / "data").rglob("*.parquet"))
    assert files == [DATA_PATH.format(chunk_index=c, file_index=f) for c, f in where]
    for key in CAMERA_KEYS.values():
        assert [(e[f"videos/{key}/chunk_index"], e[f"videos/{key}/file_index"]) for e in eps] == (
            where
        )
        assert len(list((root / "videos" / key).rglob("*.mp4"))) == 3


def test_episodes_point_to_their_rows_and_frames(rolled):
    root, eps = rolled
    fps = json.loads((root / "meta" / "info.json").read_text())["fps"]
    index = []
    for e in eps:
        path = root / DATA_PATH.format(
            chunk_index=e["data/chunk_index"], file_index=e["data/file_index"]
        )
        t = pq.read_table(path)
        assert t["episode_index"].to_pylist() == [e["episode_index"]] * e["length"]
        assert t["frame_index"].to_pylist() == list(range(e["length"]))
        index += t["index"].to_pylist()
        assert t["index"][0].as_py() == e["dataset_from_index"]
        for key in CAMERA_KEYS.values():
            # one episode per file here: it spans the whole file, from time 0
            assert e[f"videos/{key}/from_timestamp"] == 0.0
            assert e[f"videos/{key}/to_timestamp"] == pytest.approx(e["length"] / fps)
            video = root / VIDEO_PATH.format(
                video_key=key,
                chunk_index=e[f"videos/{key}/chunk_index"],
                file_index=e[f"videos/{key}/file_index"],
            )
            with av.open(str(video)) as c:
                assert sum(1 for _ in c.decode(video=0)) == e["length"]
    assert index == list(range(sum(e["length"] for e in eps)))


def test_the_default_limits_keep_one_file(exports):
    root = exports["lerobot"].path
    info = json.loads((root / "meta" / "info.json").read_text())
    assert (info["data_files_size_in_mb"], info["video_files_size_in_mb"]) == (100, 200)
    assert info["chunks_size"] == 1000
    assert [p.name for p in (root / "data").rglob("*.parquet")] == ["file-000.parquet"]


@pytest.mark.skipif(not HAVE_LEROBOT, reason="no .venv-lerobot (make test-export)")
def test_lerobot_reads_every_frame_across_files(rolled):
    root, eps = rolled
    got = _read_with_lerobot(root, "--every-frame")
    n = sum(e["length"] for e in eps)
    assert (got["frames"], got["episodes"]) == (n, 3)
    expect = [[e["episode_index"], k] for e in eps for k in range(e["length"])]
    assert got["every"] == expect
    # every frame's GoPro image is the one in its episode's file at its time
    means = []
    for e in eps:
        key = CAMERA_KEYS["gopro"]
        video = root / VIDEO_PATH.format(
            video_key=key,
            chunk_index=e[f"videos/{key}/chunk_index"],
            file_index=e[f"videos/{key}/file_index"],
        )
        with av.open(str(video)) as c:
            means += [f.to_ndarray(format="rgb24").mean() / 255.0 for f in c.decode(video=0)]
    assert np.allclose(got["gopro_means"], means, atol=2e-3)


def _read_with_lerobot(root: Path, *args: str) -> dict:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1",
           "HF_HOME": str(root.parent / "hf-home")}  # fmt: skip
    run = subprocess.run(
        [str(LEROBOT_PYTHON), str(Path(__file__).with_name("lerobot_read.py")), str(root), *args],
        capture_output=True, text=True, timeout=600, env=env,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not HAVE_LEROBOT, reason="no .venv-lerobot (make test-export)")
def test_lerobot_reads_episode_metadata_across_files(processed, tmp_path):
    """12 episodes, one file per chunk: meta/episodes holds 10 rows in chunk 0 (LeRobot
    checks a file's size only once its first 10 rows are written) and 2 in chunk 1."""
    root = tmp_path / "lr"
    options = TINY.model_copy(update={"chunks_size": 1})
    export_sessions([processed.session_dir] * 4, "lerobot", root, episodes="all", options=options)
    files = {(c, 0): root / EPISODES_PATH.format(chunk_index=c, file_index=0) for c in (0, 1)}
    assert sorted((root / "meta" / "episodes").rglob("*.parquet")) == sorted(files.values())
    rows = []
    for (chunk, file), path in files.items():
        part = pq.read_table(path).to_pylist()
        assert {(r["meta/episodes/chunk_index"], r["meta/episodes/file_index"]) for r in part} == {
            (chunk, file)
        }
        rows += part
    assert [len(pq.read_table(p)) for p in files.values()] == [10, 2]
    assert [r["episode_index"] for r in rows] == list(range(12))
    assert [(r["data/chunk_index"], r["data/file_index"]) for r in rows] == [
        (i, 0) for i in range(12)
    ]
    got = _read_with_lerobot(root)
    assert (got["frames"], got["episodes"]) == (sum(r["length"] for r in rows), 12)
    assert got["last"] == [11, rows[-1]["length"] - 1]
