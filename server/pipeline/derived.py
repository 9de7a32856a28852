"""The processing outputs under `sessions/<id>/derived/` (docs/pipeline.md): their names and
the one way to save them. Every module that reads or writes a derived file takes its name
from here."""

from __future__ import annotations

import io
import shutil
from pathlib import Path
from typing import TypeVar

import numpy as np
from pydantic import BaseModel, ValidationError

from shared.manifest import write_atomic

DERIVED_DIR = "derived"  # sessions/<id>/derived
STAMPS = ".stamps.json"  # the runner's input stamps per stage
PROCESS_JSON = "process.json"  # the runner's report of its last run (ProcessSummary)
INDEX_JSON = "index.json"  # ingest: what the session holds
THUMBS_DIR = "thumbs"  # ingest: a thumbnail per stream
SYNC_JSON = "sync.json"
EPISODES_JSON = "episodes.json"
EPISODE_FRAMES_DIR = "episodes"  # episodes/episode_NNNN.frames.npz
IMU_NPZ = "gopro_imu.npz"
IMU_JSON = "gopro_imu.json"
GRIPPER_WIDTH_NPZ = "gripper_width.npz"
GRIPPER_WIDTH_JSON = "gripper_width.json"
GRIPPER_TAGS_NPZ = "gripper_tags.npz"  # the markers' corners per frame, for inpainting
SLAM_DIR = "slam"
SLAM_TRAJECTORY_CSV = "slam/camera_trajectory.csv"  # UMI's columns, one row per GoPro frame
SLAM_TRAJECTORY_TUM = "slam/camera_trajectory.tum"
SLAM_JSON = "slam/slam.json"
SLAM_ATLAS = "slam/map_atlas.osa"
FILTER_JSON = "filter.json"

ModelT = TypeVar("ModelT", bound=BaseModel)


def derived_dir(session_dir: Path) -> Path:
    return Path(session_dir) / DERIVED_DIR


def episode_frames_file(index: int) -> str:
    """The frame table of episode `index`, relative to derived/."""
    return f"{EPISODE_FRAMES_DIR}/episode_{index:04d}.frames.npz"


def save_model(path: Path, model: BaseModel) -> None:
    """Write a pydantic model as indented JSON, atomically (write beside, then rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, model.model_dump_json(indent=2).encode())


def save_npz(path: Path, **arrays: np.ndarray) -> None:
    """Write arrays as an uncompressed .npz, atomically."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, buf.getvalue())


def load_model(path: Path, model: type[ModelT]) -> ModelT | None:
    """The model stored at `path`, or None when it is missing or does not validate."""
    try:
        return model.model_validate_json(path.read_bytes())
    except (OSError, ValidationError):
        return None


def remove(derived: Path, name: str) -> None:
    """Remove one output (a file or a folder) relative to `derived`, if it exists."""
    path = derived / name
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)
