"""Fixtures for the trainer tests: tiny synthetic exports (built once), one torch thread."""

from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch", reason="the trainers need the train extra (torch)")
pytest.importorskip("zarr", reason="the trainers need the train extra (zarr)")

from synth.datasets import pretrain_set, umi_set  # noqa: E402

torch.set_num_threads(1)  # tiny models: threads only contend on a shared machine


@pytest.fixture(scope="session")
def pretrain_export(tmp_path_factory) -> tuple[Path, object]:
    root = tmp_path_factory.mktemp("pretrain-export")
    return pretrain_set(root / "dataset.zarr.zip", episodes=24, frames=24, size=32, seed=0)


@pytest.fixture(scope="session")
def umi_export(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("umi-export")
    return umi_set(root / "dataset.zarr.zip", episodes=16, hold=12, move=12, size=32, seed=0)
