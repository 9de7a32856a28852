"""Camera trajectories: UMI's `camera_trajectory.csv`, TUM files, ORB-SLAM3's EuRoC output.

UMI's CSV has one row per GoPro frame: `frame_idx` (over the whole video from 0, across
chapters), `timestamp` (GoPro video time, s), `state` (ORB-SLAM3's tracking state number),
`is_lost`, `is_keyframe`, and the camera-to-world pose `x,y,z` (m) `q_x,q_y,q_z,q_w`.
Lost frames have a zero position and identity rotation. TUM has `t x y z qx qy qz qw` for
tracked frames only.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from server.pipeline.trajectory import COLUMNS
from shared.manifest import write_atomic

CSV_COLUMNS = COLUMNS  # UMI's camera_trajectory.csv (server.pipeline.trajectory reads it)
STATE_OK = 2  # ORB-SLAM3's Tracking::eTrackingState: OK = 2, RECENTLY_LOST = 3, LOST = 4
STATE_LOST = 4


class TrajectoryError(ValueError):
    """A trajectory file cannot be read."""


@dataclass
class Trajectory:
    """Per-frame poses. `T_wc` (N,4,4) is NaN where `lost`."""

    frame_idx: np.ndarray
    t_s: np.ndarray
    state: np.ndarray
    lost: np.ndarray
    keyframe: np.ndarray
    T_wc: np.ndarray

    def __len__(self) -> int:
        return len(self.frame_idx)

    @property
    def tracked(self) -> np.ndarray:
        return ~self.lost

    def transformed(self, S: np.ndarray, scale: float = 1.0) -> Trajectory:
        """World change p' = scale R p + t (S = [R t]) applied to every tracked pose."""
        T = self.T_wc.copy()
        T[:, :3, 3] = scale * T[:, :3, 3]
        T = np.einsum("ij,njk->nik", S, T)
        return Trajectory(self.frame_idx, self.t_s, self.state, self.lost, self.keyframe, T)


def _quat(T: np.ndarray) -> np.ndarray:
    q = np.zeros((len(T), 4))
    q[:, 3] = 1
    ok = np.isfinite(T).all(axis=(1, 2))
    if ok.any():
        q[ok] = Rotation.from_matrix(T[ok, :3, :3]).as_quat()  # x, y, z, w
    return q


def csv_text(traj: Trajectory) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    q = _quat(traj.T_wc)
    for i in range(len(traj)):
        lost = bool(traj.lost[i])
        p = np.zeros(3) if lost else traj.T_wc[i, :3, 3]
        qi = (0.0, 0.0, 0.0, 1.0) if lost else q[i]
        w.writerow(
            [int(traj.frame_idx[i]), f"{traj.t_s[i]:.6f}", int(traj.state[i]), lost,
             bool(traj.keyframe[i]), *(f"{v:.9f}" for v in p), *(f"{v:.9f}" for v in qi)]
        )  # fmt: skip
    return buf.getvalue()


def tum_text(traj: Trajectory) -> str:
    q = _quat(traj.T_wc)
    rows = [
        f"{traj.t_s[i]:.6f} " + " ".join(f"{v:.9f}" for v in (*traj.T_wc[i, :3, 3], *q[i]))
        for i in range(len(traj))
        if not traj.lost[i]
    ]
    return "\n".join(rows) + ("\n" if rows else "")


def write_trajectory(traj: Trajectory, csv_path: Path, tum_path: Path) -> None:
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(csv_path, csv_text(traj).encode())
    write_atomic(tum_path, tum_text(traj).encode())


def _pose(xyz, quat_xyzw) -> np.ndarray:
    T = np.tile(np.eye(4), (len(xyz), 1, 1))
    if len(xyz):
        T[:, :3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
        T[:, :3, 3] = xyz
    return T


def read_umi_csv(path: Path) -> Trajectory:
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        missing = set(CSV_COLUMNS) - set(rows[0] if rows else CSV_COLUMNS)
        if missing:
            raise TrajectoryError(f"{path.name}: missing columns {sorted(missing)}")

        def col(name, kind=float):
            return np.array([kind(r[name]) for r in rows])

        def flag(name):
            return np.array([r[name].strip().lower() in ("1", "true") for r in rows], bool)

        lost = flag("is_lost")
        T = _pose(
            np.stack([col("x"), col("y"), col("z")], 1).reshape(-1, 3),
            np.stack([col("q_x"), col("q_y"), col("q_z"), col("q_w")], 1).reshape(-1, 4),
        )
    except (OSError, KeyError, ValueError) as exc:
        raise TrajectoryError(f"{path.name}: not a UMI camera_trajectory.csv ({exc})") from exc
    T[lost] = np.nan
    return Trajectory(
        col("frame_idx", int), col("timestamp"), col("state", int), lost, flag("is_keyframe"), T
    )


def read_tum(path: Path) -> np.ndarray:
    """(N, 8) rows `t x y z qx qy qz qw` of a TUM (or EuRoC-saved) file; # comments skipped."""
    try:
        data = np.loadtxt(path, comments="#", ndmin=2)
    except (OSError, ValueError) as exc:
        raise TrajectoryError(f"{Path(path).name}: not a TUM trajectory ({exc})") from exc
    if data.size == 0:
        return np.zeros((0, 8))
    if data.shape[1] != 8:
        raise TrajectoryError(f"{Path(path).name}: TUM rows have 8 columns, not {data.shape[1]}")
    return data


def from_tum(rows: np.ndarray, frame_times: np.ndarray) -> Trajectory:
    """A TUM trajectory on the video's frames: each row on the frame nearest its time
    (within half a frame period); frames without a row are lost."""
    n = len(frame_times)
    T = np.full((n, 4, 4), np.nan)
    lost = np.ones(n, bool)
    if len(rows) and n:
        period = np.median(np.diff(frame_times)) if n > 1 else 1.0
        idx = (
            np.clip(np.searchsorted(frame_times, rows[:, 0]), 1, n - 1)
            if n > 1
            else np.zeros(len(rows), int)
        )
        if n > 1:
            left = idx - 1
            idx = np.where(
                np.abs(frame_times[left] - rows[:, 0]) < np.abs(frame_times[idx] - rows[:, 0]),
                left,
                idx,
            )
        near = np.abs(frame_times[idx] - rows[:, 0]) <= period / 2
        T[idx[near]] = _pose(rows[near, 1:4], rows[near, 4:8])
        lost[idx[near]] = False
    state = np.where(lost, STATE_LOST, STATE_OK)
    return Trajectory(np.arange(n), frame_times.copy(), state, lost, np.zeros(n, bool), T)
