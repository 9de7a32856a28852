"""UMI's relative pose representation: poses as 4x4 matrices relative to the current one,
rotations as UMI's 6-D form (the first two rows of the rotation matrix)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def pose_matrices(pos: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """(N, 3) positions and axis-angle rotations -> (N, 4, 4)."""
    mats = np.zeros((len(pos), 4, 4))
    mats[:, :3, :3] = Rotation.from_rotvec(np.asarray(rotvec, np.float64)).as_matrix()
    mats[:, :3, 3] = pos
    mats[:, 3, 3] = 1.0
    return mats


def relative(poses: np.ndarray, base: np.ndarray) -> np.ndarray:
    """poses (..., 4, 4) in the frame of `base` (4, 4): inv(base) @ pose."""
    return np.linalg.inv(base) @ poses


def to_pose9(mats: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 9): position, then the rotation's first two rows."""
    rot6 = mats[..., :2, :3].reshape(*mats.shape[:-2], 6)
    return np.concatenate([mats[..., :3, 3], rot6], axis=-1)


def from_pose9(d9: np.ndarray) -> np.ndarray:
    """(..., 9) -> (..., 4, 4), the rotation re-orthonormalised (Gram-Schmidt)."""
    a1, a2 = d9[..., 3:6], d9[..., 6:9]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    b2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = b2 / np.linalg.norm(b2, axis=-1, keepdims=True)
    b3 = np.cross(b1, b2)
    mats = np.zeros((*d9.shape[:-1], 4, 4))
    mats[..., :3, :3] = np.stack([b1, b2, b3], axis=-2)
    mats[..., :3, 3] = d9[..., :3]
    mats[..., 3, 3] = 1.0
    return mats


def matrices_to_pos_rotvec(mats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    flat = mats.reshape(-1, 4, 4)
    rotvec = Rotation.from_matrix(flat[:, :3, :3]).as_rotvec()
    return flat[:, :3, 3].reshape(*mats.shape[:-2], 3), rotvec.reshape(*mats.shape[:-2], 3)
