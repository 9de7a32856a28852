"""Reading the exports a trainer trains on: UMI's replay buffer and the pre-training set.

Both are zarr (format 2) stores, usually a `dataset.zarr.zip` ZipStore, with `data/<key>`
arrays of N frames and `meta/episode_ends`. The key names are the export's contract
(docs/training.md), imported from `server.exports.keys`, which the writers use too.
Images are JpegXl chunks of one frame under the codec id UMI registers
(`imagecodecs_jpegxl`); `register_jpegxl` makes that id readable if nothing else did.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# the export's key names, from the module the writers take them from (re-exported: ds.RGB)
from server.exports.keys import (  # noqa: F401
    DATASET_FILE,
    DEMO_START_POSE,
    EEF_POS,
    EEF_ROT,
    EPISODE_ENDS,
    FUTURE_INDEX,
    GRIPPER_WIDTH,
    IMAGE_KEYS,
    LEFT_TACTILE,
    PRETRAIN_KEYS,
    RGB,
    RIGHT_TACTILE,
    UMI_KEYS,
)
from server.trainers.plugin import DatasetRefused


def register_jpegxl() -> None:
    """Make `imagecodecs_jpegxl` decodable with UMI's codec class (the one the exports write)."""
    from server.exports.jpegxl import register

    register()


@dataclass
class Episodes:
    """Episode boundaries: frame ranges [starts[i], ends[i])."""

    ends: np.ndarray

    @property
    def starts(self) -> np.ndarray:
        return np.concatenate([[0], self.ends[:-1]])

    def episode_of(self, frames: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.ends, frames, side="right")


class ReplayBuffer:
    """An opened export: its `data` arrays (lazy, zarr) and its episodes."""

    def __init__(self, path: Path, required: Iterable[str], format_name: str) -> None:
        try:
            import zarr
        except ImportError as exc:
            raise DatasetRefused(f"reading exports needs the train extra (zarr): {exc}") from exc

        register_jpegxl()
        required = tuple(required)
        self.path = resolve_dataset(path)
        try:
            self._store = (
                zarr.ZipStore(str(self.path), mode="r")
                if self.path.suffix == ".zip"
                else zarr.DirectoryStore(str(self.path))
            )
            root = zarr.open_group(self._store, mode="r")
            self.data, meta = root["data"], root["meta"]
            ends = np.asarray(meta[EPISODE_ENDS][:], dtype=np.int64)
        except (KeyError, OSError, ValueError) as exc:
            raise DatasetRefused(
                f"{self.path} is not a {format_name} export (zarr with data/ and "
                f"meta/{EPISODE_ENDS}): {exc}"
            ) from exc
        missing = [k for k in required if k not in self.data]
        if missing:
            have = ", ".join(sorted(self.data.array_keys()))
            raise DatasetRefused(
                f"{self.path} lacks {', '.join(missing)} (a {format_name} export has them; "
                f"this one has {have})"
            )
        self.n_frames = int(self.data[required[0]].shape[0])
        if len(ends) == 0 or np.any(np.diff(ends) <= 0) or ends[0] <= 0:
            raise DatasetRefused(f"{self.path}: meta/{EPISODE_ENDS} is empty or not increasing")
        if ends[-1] != self.n_frames:
            raise DatasetRefused(
                f"{self.path}: episodes end at {ends[-1]} but the data has {self.n_frames} frames"
            )
        self.episodes = Episodes(ends)
        self._memory: dict[str, np.ndarray] = {}

    def preload(self, keys: Iterable[str], budget_bytes: int) -> list[str]:
        """Decode the image arrays `keys` into memory once, if they fit in `budget_bytes`
        together; returns the keys held in memory."""
        keys = list(keys)
        size = sum(int(np.prod(self.data[k].shape)) * self.data[k].dtype.itemsize for k in keys)
        if size > budget_bytes:
            return []
        for key in keys:
            self._memory[key] = np.asarray(self.data[key][:])
        return keys

    def array(self, key: str) -> np.ndarray:
        """A whole array in memory (low-dimensional data)."""
        return np.asarray(self.data[key][:])

    def images(self, key: str, frames: np.ndarray | None = None) -> np.ndarray:
        """Decoded images (N, H, W, 3) uint8 of `frames` (all when None)."""
        arr = self._memory.get(key, self.data[key])
        if key in self._memory:
            return arr if frames is None else arr[np.asarray(frames)]
        if frames is None:
            return np.asarray(arr[:])
        return np.asarray(arr.get_orthogonal_selection((np.asarray(frames),)))

    def close(self) -> None:
        if hasattr(self._store, "close"):
            self._store.close()

    def __enter__(self) -> ReplayBuffer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def resolve_dataset(path: Path) -> Path:
    """An export folder or the store itself -> the store; a clear error when absent."""
    path = Path(path)
    if path.is_dir() and (path / DATASET_FILE).exists():
        return path / DATASET_FILE
    if path.exists():
        return path
    raise DatasetRefused(f"no dataset at {path}")


def open_umi(path: Path) -> ReplayBuffer:
    return ReplayBuffer(path, UMI_KEYS, "umi")


def open_pretrain(path: Path) -> ReplayBuffer:
    return ReplayBuffer(path, PRETRAIN_KEYS, "pretrain")
