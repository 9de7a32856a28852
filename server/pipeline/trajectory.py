"""UMI's `camera_trajectory.csv` (`derived/slam/`, written by the slam stage or supplied by
the user): the one reader and writer of the file; the stages and exports read it here.

One row per GoPro frame SLAM saw, columns
`frame_idx,timestamp,state,is_lost,is_keyframe,x,y,z,q_x,q_y,q_z,q_w`: frame_idx = GoPro
frame index over the whole video from 0 (across chapters), timestamp = video time in s,
state = ORB-SLAM3's tracking state number (docs/slam.md), pose = camera to world, metres.
Lost rows hold a zero position and identity rotation (UMI's own files: zeros); a frame
with no row is lost.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from shared.manifest import write_atomic

COLUMNS = (
    "frame_idx",
    "timestamp",
    "state",
    "is_lost",
    "is_keyframe",
    "x",
    "y",
    "z",
    "q_x",
    "q_y",
    "q_z",
    "q_w",
)
_TRUE = ("true", "1")


class TrajectoryError(ValueError):
    """A trajectory file cannot be read."""


@dataclass
class Trajectory:
    """Per-frame camera poses, rows in frame order. `T_wc` (N,4,4) is NaN where `lost`."""

    frame_idx: np.ndarray  # int64, ascending
    t_s: np.ndarray
    state: np.ndarray
    lost: np.ndarray  # bool
    keyframe: np.ndarray  # bool
    T_wc: np.ndarray

    def __len__(self) -> int:
        return len(self.frame_idx)

    @property
    def tracked(self) -> np.ndarray:
        return ~self.lost

    @property
    def xyz(self) -> np.ndarray:
        """(N, 3) camera positions; zero where lost, as in the CSV."""
        return np.where(self.lost[:, None], 0.0, self.T_wc[:, :3, 3])

    @property
    def quat_xyzw(self) -> np.ndarray:
        """(N, 4) camera-to-world rotations; identity where lost."""
        q = np.zeros((len(self), 4))
        q[:, 3] = 1
        if self.tracked.any():
            q[self.tracked] = Rotation.from_matrix(self.T_wc[self.tracked, :3, :3]).as_quat()
        return q

    def lost_frames(self, first: int, last: int) -> int:
        """Frames first..last (inclusive) that are lost or have no row."""
        lo, hi = np.searchsorted(self.frame_idx, [first, last + 1])
        return (last - first + 1) - int(self.tracked[lo:hi].sum())

    def dense(self) -> Trajectory:
        """One row per frame index 0..last: frames without a row become lost rows."""
        n = int(self.frame_idx[-1]) + 1 if len(self) else 0
        T = np.full((n, 4, 4), np.nan)
        lost = np.ones(n, bool)
        state = np.full(n, -1, np.int64)
        keyframe = np.zeros(n, bool)
        t = np.interp(np.arange(n), self.frame_idx, self.t_s) if len(self) else np.zeros(0)
        i = self.frame_idx
        T[i], lost[i], state[i], keyframe[i], t[i] = (
            self.T_wc, self.lost, self.state, self.keyframe, self.t_s)  # fmt: skip
        return Trajectory(np.arange(n), t, state, lost, keyframe, T)

    def transformed(self, S: np.ndarray, scale: float = 1.0) -> Trajectory:
        """World change p' = scale R p + t (S = [R t]) applied to every tracked pose."""
        T = self.T_wc.copy()
        T[:, :3, 3] = scale * T[:, :3, 3]
        T = np.einsum("ij,njk->nik", S, T)
        return Trajectory(self.frame_idx, self.t_s, self.state, self.lost, self.keyframe, T)


def pose_matrices(xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """(N, 4, 4) from positions and (x, y, z, w) quaternions."""
    T = np.tile(np.eye(4), (len(xyz), 1, 1))
    if len(xyz):
        T[:, :3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
        T[:, :3, 3] = xyz
    return T


def read_trajectory(path: Path) -> Trajectory:
    """Read the CSV (rows sorted by frame_idx). A row is lost when `is_lost` says so or its
    quaternion is not a rotation (UMI writes zeros). Raises TrajectoryError (a ValueError)
    with the file's name when the columns are not UMI's or a value does not parse."""
    name = Path(path).name
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise TrajectoryError(f"{name}: no column {', '.join(missing)} (UMI's columns)")
            rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise TrajectoryError(f"{name}: not readable ({exc})") from exc
    n = len(rows)
    num = np.zeros((n, 8))  # timestamp, x, y, z, q_x, q_y, q_z, q_w
    ints = np.zeros((n, 2), np.int64)
    flags = np.zeros((n, 2), bool)
    for k, row in enumerate(rows):
        try:
            ints[k] = int(row["frame_idx"]), int(row["state"])
            flags[k] = (row["is_lost"].strip().lower() in _TRUE,
                        row["is_keyframe"].strip().lower() in _TRUE)  # fmt: skip
            num[k] = [float(row[c]) for c in ("timestamp", *COLUMNS[5:])]
        except (ValueError, AttributeError) as exc:
            raise TrajectoryError(f"{name} line {k + 2}: {exc}") from exc
    order = np.argsort(ints[:, 0], kind="stable")
    ints, flags, num = ints[order], flags[order], num[order]
    q = num[:, 4:8]
    norm = np.linalg.norm(q, axis=1)
    lost = flags[:, 0] | ~(norm > 0.5) | ~np.isfinite(num).all(axis=1)
    T = np.full((n, 4, 4), np.nan)
    T[~lost] = pose_matrices(num[~lost, 1:4], q[~lost] / norm[~lost, None])
    return Trajectory(ints[:, 0], num[:, 0], ints[:, 1], lost, flags[:, 1] & ~lost, T)


def csv_text(traj: Trajectory) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    xyz, q = traj.xyz, traj.quat_xyzw
    for i in range(len(traj)):
        w.writerow(
            [int(traj.frame_idx[i]), f"{traj.t_s[i]:.6f}", int(traj.state[i]),
             bool(traj.lost[i]), bool(traj.keyframe[i]), *(f"{v:.9f}" for v in xyz[i]),
             *(f"{v:.9f}" for v in q[i])]
        )  # fmt: skip
    return buf.getvalue()


def write_trajectory_csv(traj: Trajectory, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, csv_text(traj).encode())
