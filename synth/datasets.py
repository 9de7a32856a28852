"""Tiny exports in the layouts the trainers read (docs/training.md), with tasks whose answer
only the tactile images show: for the trainers' tests, the demo and the benchmark.

`write_replay_buffer` writes them with the export's own replay-buffer writer
(`server.exports.replay_buffer`); the key names are the export's (`server.exports.keys`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from server.exports import keys

QUADRANTS = 4  # what a tactile image shows: a pressed blob in one of 4 quadrants
TINTS = np.array([[200, 60, 60], [60, 200, 60], [60, 60, 200], [200, 200, 60]], np.uint8)
TOP_COLOURS = TINTS
BOTTOM_COLOURS = np.array([[20, 20, 20], [240, 240, 240], [120, 20, 160], [20, 160, 160]], np.uint8)
# Encoders and networks small enough to train in seconds on one CPU core (tests, demo).
TINY_VIT = {"image_size": 32, "patch_size": 8, "width": 32, "layers": 1, "heads": 2,
            "output_dim": 32}  # fmt: skip
TINY_POLICY = {
    "vit": {**TINY_VIT, "patch_size": 16},
    "frame_hz": 10.0,
    "down_dims": [32, 64],
    "step_embed_dim": 32,
    "batch_size": 32,
    "inference_steps": 16,
    "prediction_type": "sample",
    "learning_rate": 2e-3,
    "encoder_learning_rate": 2e-3,
    "log_every": 20,
}
DIRECTIONS = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], np.float32)


def write_replay_buffer(
    path: Path,
    arrays: dict[str, np.ndarray],
    episode_ends: np.ndarray,
    jpegxl_level: int | None = None,
    lossless: bool = True,
) -> Path:
    """Write `arrays` (images: (N, H, W, 3) uint8) as a `dataset.zarr.zip`, with the
    export's own writer (lossless JPEG XL at effort 1 by default: exact and quick)."""
    from server.exports.replay_buffer import ReplayBufferWriter

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = ReplayBufferWriter(path, episode_ends)
    try:
        for key, value in arrays.items():
            if value.dtype == np.uint8 and value.ndim == 4:
                size = (value.shape[2], value.shape[1])
                writer.image_array(key, size, jpegxl_level, effort=1, lossless=lossless)
                writer.fill(key, value)
            else:
                writer.lowdim(key, value)
    finally:
        writer.close()
    return path


def tactile_image(quadrant: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """A grey gel with a pressed blob in `quadrant` (0..3), plus sensor noise."""
    img = np.full((size, size, 3), 110, np.int16) + rng.integers(-12, 13, (size, size, 1))
    h = size // 2
    y, x = divmod(quadrant, 2)
    img[y * h + h // 4 : y * h + 3 * h // 4, x * h + h // 4 : x * h + 3 * h // 4] = 240
    return np.clip(img, 0, 255).astype(np.uint8)


def _tinted(tint: int, size: int, rng: np.random.Generator) -> np.ndarray:
    img = TINTS[tint][None, None, :].astype(np.int16) + rng.integers(-15, 16, (size, size, 3))
    return img


def pretrain_set(
    path: Path, episodes: int = 24, frames: int = 24, size: int = 32, seed: int = 0
) -> tuple[Path, np.ndarray]:
    """A pre-training set where the next frame depends on what only the tactile shows.

    GoPro frame k of an episode: the top half in the episode's colour, the bottom half in
    colour q_{k-1}; the tactile images at k show a press in quadrant q_k (random per frame).
    So frame k+1 is (the top colour, seen in frame k; q_k, felt at k): with the tactile
    zeroed one can only guess among 4 futures. Returns the path and, per frame, the
    (top colour, felt quadrant) pair that decides its future.
    """
    rng = np.random.default_rng(seed)
    n = episodes * frames
    rgb = np.zeros((n, size, size, 3), np.uint8)
    left, right = np.zeros_like(rgb), np.zeros_like(rgb)
    future = np.zeros(n, np.int64)
    labels = np.zeros((n, 2), np.int64)
    for e in range(episodes):
        quadrants = rng.integers(0, QUADRANTS, frames)
        for k in range(frames):
            i = e * frames + k
            bottom = int(quadrants[k - 1]) if k > 0 else int(rng.integers(QUADRANTS))
            rgb[i] = split_frame(e % len(TOP_COLOURS), bottom, size, rng)
            left[i] = tactile_image(int(quadrants[k]), size, rng)
            right[i] = tactile_image(int(quadrants[k]), size, rng)
            future[i] = min(i + 1, (e + 1) * frames - 1)
            labels[i] = e % len(TOP_COLOURS), quadrants[k]
    ends = np.arange(1, episodes + 1) * frames
    arrays = {
        keys.RGB: rgb,
        keys.LEFT_TACTILE: left,
        keys.RIGHT_TACTILE: right,
        keys.FUTURE_INDEX: future,
    }
    return write_replay_buffer(path, arrays, ends), labels


def split_frame(top: int, bottom: int, size: int, rng: np.random.Generator) -> np.ndarray:
    img = np.empty((size, size, 3), np.int16)
    img[: size // 2] = TOP_COLOURS[top]
    img[size // 2 :] = BOTTOM_COLOURS[bottom]
    img += rng.integers(-10, 11, (size, size, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def umi_set(
    path: Path,
    episodes: int = 16,
    hold: int = 4,
    move: int = 20,
    size: int = 32,
    step_m: float = 0.01,
    seed: int = 0,
    nan_pose_at: int | None = None,
) -> Path:
    """A UMI replay buffer whose motion only the tactile images foretell.

    Each episode holds still for `hold` frames, then moves `step_m` per frame for `move`
    frames in one of 4 directions of the plane; the tactile images show that direction (a
    press in quadrant d) from the first frame, the GoPro image shows nothing of it. At the
    last still frame the next action chunk is the motion: only the tactile input can say
    which way. `nan_pose_at`: a frame whose position is NaN (a corrupt export).
    """
    rng = np.random.default_rng(seed)
    frames = hold + move
    n = episodes * frames
    pos = np.zeros((n, 3), np.float32)
    rot = np.zeros((n, 3), np.float32)
    width = np.zeros((n, 1), np.float32)
    rgb = np.zeros((n, size, size, 3), np.uint8)
    left, right = np.zeros_like(rgb), np.zeros_like(rgb)
    for e in range(episodes):
        d = e % QUADRANTS
        start = rng.uniform(-0.1, 0.1, 3).astype(np.float32) + np.array([0.4, 0, 0.2])
        orientation = Rotation.from_rotvec(rng.uniform(-0.3, 0.3, 3))
        steps = np.clip(np.arange(frames) - hold + 1, 0, None)[:, None]
        sl = slice(e * frames, (e + 1) * frames)
        # the motion is along d in the gripper's own frame: relative actions are the same
        pos[sl] = start + steps * step_m * orientation.apply(DIRECTIONS[d])
        rot[sl] = orientation.as_rotvec()
        width[sl] = 0.08
        for k in range(frames):
            i = e * frames + k
            rgb[i] = np.clip(_tinted(0, size, rng), 0, 255)
            left[i] = tactile_image(d, size, rng)
            right[i] = tactile_image(d, size, rng)
    if nan_pose_at is not None:
        pos[nan_pose_at] = np.nan
    ends = np.arange(1, episodes + 1) * frames
    start_pose = np.concatenate([pos, rot], axis=1)[np.repeat(ends - frames, frames)]
    end_pose = np.concatenate([pos, rot], axis=1)[np.repeat(ends - 1, frames)]
    arrays = {
        keys.EEF_POS: pos,
        keys.EEF_ROT: rot,
        keys.GRIPPER_WIDTH: width,
        keys.DEMO_START_POSE: start_pose.astype(np.float64),
        keys.DEMO_END_POSE: end_pose.astype(np.float64),
        keys.RGB: rgb,
        keys.LEFT_TACTILE: left,
        keys.RIGHT_TACTILE: right,
    }
    return write_replay_buffer(path, arrays, ends)
