"""Reading a replay buffer the way UMI's training code does, written from UMI's sources
(`diffusion_policy/codecs/imagecodecs_numcodecs.py`, `common/replay_buffer.py`,
`common/sampler.py`): its codec class registered under `imagecodecs_jpegxl`, the zip
store copied into memory, a SequenceSampler window of observations and actions."""

from __future__ import annotations

import imagecodecs
import numcodecs
import numpy as np
import scipy.interpolate as si
import zarr
from numcodecs.abc import Codec
from scipy.spatial.transform import Rotation, Slerp


class UmiJpegXl(Codec):
    """UMI's class: exactly these keyword parameters, nothing else."""

    codec_id = "imagecodecs_jpegxl"

    def __init__(self, level=None, effort=None, distance=None, lossless=None,
                 decodingspeed=None, photometric=None, planar=None, usecontainer=None,
                 index=None, keeporientation=None, numthreads=None):  # fmt: skip
        self.level, self.effort, self.distance = level, effort, distance
        self.lossless, self.decodingspeed = bool(lossless), decodingspeed
        self.photometric, self.planar, self.usecontainer = photometric, planar, usecontainer
        self.index, self.keeporientation, self.numthreads = index, keeporientation, numthreads

    def encode(self, buf):
        raise NotImplementedError

    def decode(self, buf, out=None):
        return imagecodecs.jpegxl_decode(
            buf, index=self.index, keeporientation=self.keeporientation,
            numthreads=self.numthreads, out=out,
        )  # fmt: skip


def register_umi_codec() -> None:
    numcodecs.register_codec(UmiJpegXl)


def load_into_memory(path) -> zarr.Group:
    """UmiDataset(cache_dir=None): ReplayBuffer.copy_from_store(zip, zarr.MemoryStore())."""
    register_umi_codec()
    mem = zarr.MemoryStore()
    with zarr.ZipStore(str(path), mode="r") as zip_store:
        src = zarr.group(zip_store)
        root = zarr.group(store=mem)
        zarr.copy_store(zip_store, mem, source_path="/meta", dest_path="/meta")
        root.create_group("data", overwrite=True)
        for key in src["data"]:  # noqa: SIM118  (a zarr group)
            zarr.copy_store(zip_store, mem, source_path=f"/data/{key}", dest_path=f"/data/{key}")
    for _, arr in root["data"].arrays():
        assert arr.shape[0] == root["meta"]["episode_ends"][-1]
    return root


def sample(root, current: int, start: int, end: int, obs_horizon=2, down=3, action_horizon=16):
    """SequenceSampler.sample_sequence for camera0_rgb + robot0 low-dim keys."""
    data = root["data"]
    out = {}
    n_valid = min(obs_horizon, (current - start) // down + 1)
    rgb = data["camera0_rgb"][current - (n_valid - 1) * down : current + 1 : down]
    if len(rgb) < obs_horizon:
        rgb = np.concatenate([np.repeat(rgb[:1], obs_horizon - len(rgb), 0), rgb])
    out["camera0_rgb"] = rgb
    idx = np.array([current - i * down for i in range(obs_horizon)], np.float32)[::-1]
    idx = np.clip(idx, start, end - 1)
    lo, hi = max(int(idx[0]) - 5, start), min(int(idx[-1]) + 2 + 5, end)
    pos = data["robot0_eef_pos"][:]
    out["robot0_eef_pos"] = si.interp1d(np.arange(lo, hi), pos[lo:hi], axis=0)(idx)
    rot = data["robot0_eef_rot_axis_angle"][:]
    slerp = Slerp(np.arange(lo, hi), Rotation.from_rotvec(rot[lo:hi]))
    out["robot0_eef_rot_axis_angle"] = slerp(idx).as_rotvec()
    action = np.concatenate(
        [pos, rot, data["robot0_gripper_width"][:]], axis=-1
    )  # no 'action' key: UMI builds it from eef_pos, eef_rot_axis_angle, gripper_width
    window = action[current : min(end, current + (action_horizon - 1) * down + 1) : down]
    assert len(window) == action_horizon
    out["action"] = window
    return out


def sampler_indices(ends: np.ndarray, action_horizon=16, down=3) -> list[tuple[int, int, int]]:
    out = []
    for i, end in enumerate(ends):
        start = 0 if i == 0 else int(ends[i - 1])
        for current in range(start, int(end)):
            if end >= current + (action_horizon - 1) * down + 1:
                out.append((current, start, int(end)))
    return out
