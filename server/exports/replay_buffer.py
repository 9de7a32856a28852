"""A UMI replay buffer (zarr format 2) written into a ZipStore, image chunks streamed in.

The layout is the one UMI's `ReplayBuffer` saves and `UmiDataset` loads: groups `data/`
and `meta/`; `meta/episode_ends` (int64, uncompressed); low-dimensional arrays
uncompressed, chunked along time as UMI's `get_optimal_chunks` chunks its first episode
(about 2 MB per chunk); image arrays (N, H, W, 3) uint8, one frame per chunk, JPEG XL
encoded. Image chunks arrive already encoded (from the workers) and are stored under
their zarr keys directly; `verify` then checks that every chunk of every array is there,
since UMI reads a missing image chunk as a black frame.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import zarr

from server.exports.errors import ExportError
from server.exports.jpegxl import register, umi_compressor
from server.exports.keys import EPISODE_ENDS

TARGET_CHUNK_BYTES = 2e6


def lowdim_chunks(first_episode: int, shape: tuple[int, ...], dtype) -> tuple[int, ...]:
    """The time chunk length UMI's replay buffer picks for an array, from its first episode."""
    row = int(np.dtype(dtype).itemsize * np.prod(shape[1:], dtype=np.int64))
    length = min(first_episode, math.ceil(TARGET_CHUNK_BYTES / max(1, row)))
    return (max(1, length), *shape[1:])


class ReplayBufferWriter:
    def __init__(self, path: Path, episode_ends: np.ndarray) -> None:
        register()
        ends = np.asarray(episode_ends, np.int64)
        if len(ends) == 0 or np.any(np.diff(np.concatenate([[0], ends])) <= 0):
            raise ExportError("episode_ends must be strictly increasing and non-empty")
        self.path, self.n, self.first = Path(path), int(ends[-1]), int(ends[0])
        self.store = zarr.ZipStore(str(self.path), mode="w")
        self.root = zarr.group(store=self.store)
        self.data = self.root.create_group("data")
        meta = self.root.create_group("meta")
        meta.array(EPISODE_ENDS, ends, dtype=np.int64, compressor=None)
        self.images: dict[str, tuple[int, int]] = {}

    def lowdim(self, name: str, values: np.ndarray) -> None:
        values = np.asarray(values)
        if len(values) != self.n:
            raise ExportError(f"{name}: {len(values)} rows for {self.n} steps")
        chunks = lowdim_chunks(self.first, values.shape, values.dtype)
        self.data.array(name, values, chunks=chunks, compressor=None)

    def image_array(
        self,
        name: str,
        size: tuple[int, int],
        level: int | None,
        effort: int | None = None,
        lossless: bool = False,
    ) -> None:
        w, h = size
        self.data.create_dataset(
            name,
            shape=(self.n, h, w, 3),
            chunks=(1, h, w, 3),
            dtype=np.uint8,
            compressor=umi_compressor(level, effort, lossless),
        )
        self.images[name] = (h, w)

    def fill(self, name: str, images: np.ndarray) -> None:
        """A whole image array from memory, encoded here (small sets: `synth.datasets`)."""
        self.data[name][:] = images

    def put_chunk(self, name: str, step: int, encoded: bytes) -> None:
        self.store[f"data/{name}/{step}.0.0.0"] = encoded

    def close(self) -> None:
        self.store.close()


def verify(path: Path) -> None:
    """Every chunk of every array of the store is present; episode_ends matches the data."""
    store = zarr.ZipStore(str(path), mode="r")
    try:
        names = set(store.zf.namelist())  # the zip's central directory, read once
        root = zarr.open_group(store=store, mode="r")
        ends = root["meta"][EPISODE_ENDS][:]
        for key, arr in root["data"].arrays():
            if arr.shape[0] != ends[-1]:
                raise ExportError(f"data/{key} has {arr.shape[0]} steps, episode_ends {ends[-1]}")
            grid = [range(math.ceil(s / c)) for s, c in zip(arr.shape, arr.chunks, strict=True)]
            missing = sum(
                f"data/{key}/" + ".".join(map(str, ix)) not in names
                for ix in np.ndindex(*[len(g) for g in grid])
            )
            if missing:
                raise ExportError(f"data/{key}: {missing} chunks missing after writing")
    finally:
        store.close()
