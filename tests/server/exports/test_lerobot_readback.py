"""The LeRobot export read back by LeRobot's own `LeRobotDataset` (lerobot 0.4.4 in its own
venv, `.venv-lerobot`, built by `make test-export`: it pins torch<2.11)."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
import pytest

REPO = Path(__file__).resolve().parents[3]
LEROBOT_PYTHON = REPO / ".venv-lerobot" / "bin" / "python"
# the stamp `make test-export` writes once lerobot is installed (not a half-built venv)
HAVE_LEROBOT = (REPO / ".venv-lerobot" / ".installed").exists()

pytestmark = pytest.mark.skipif(
    not HAVE_LEROBOT, reason="no .venv-lerobot (make test-export builds it)"
)


def test_lerobot_dataset_reads_the_export(exports):
    root = exports["lerobot"].path
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1",
           "HF_HOME": str(root.parent / "hf-home")}  # fmt: skip
    run = subprocess.run(
        [str(LEROBOT_PYTHON), str(Path(__file__).with_name("lerobot_read.py")), str(root)],
        capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert (got["frames"], got["episodes"], got["fps"]) == (389, 2, 60)
    assert got["cameras"] == [
        "observation.images.gopro", "observation.images.tactile_left",
        "observation.images.tactile_right",
    ]  # fmt: skip
    assert got["task"] == "ViTaMIn demonstration"
    assert got["gopro_shape"] == [3, 96, 96] and got["tactile_shape"] == [3, 64, 64]
    assert got["last"] == [1, 238]
    assert got["window_action"] == [3, 7] and got["window_gopro"] == [2, 3, 96, 96]
    table = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet")
    assert np.allclose(got["state_0"], table["observation.state"][0].as_py())
    path = root / "videos" / "observation.images.gopro" / "chunk-000" / "file-000.mp4"
    with av.open(str(path)) as c:
        first = next(c.decode(video=0)).to_ndarray(format="rgb24") / 255.0
    assert np.allclose(got["gopro_0_mean"], first.mean(axis=(0, 1)), atol=1e-3)
