"""The slam stage's trajectory files besides UMI's CSV (`server.pipeline.trajectory`, the
one reader and writer of `camera_trajectory.csv`): TUM files (`t x y z qx qy qz qw`,
tracked frames only), ORB-SLAM3's saved EuRoC trajectories, and the poses of frames
`frame_step` skipped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from server.pipeline.trajectory import (
    Trajectory,
    TrajectoryError,
    pose_matrices,
    write_trajectory_csv,
)
from shared.manifest import write_atomic

STATE_OK = 2  # ORB-SLAM3's Tracking::eTrackingState: OK = 2, RECENTLY_LOST = 3, LOST = 4
STATE_LOST = 4
STATE_INTERPOLATED = 6  # not ORB-SLAM3's: skipped (frame_step), pose interpolated


def interpolate_skipped(traj: Trajectory, skipped: np.ndarray, max_gap: int) -> Trajectory:
    """Poses for the `skipped` frames that lie between two tracked frames at most `max_gap`
    frames apart (the frames `frame_step` left out): position linear and rotation SLERP in
    time; their state becomes STATE_INTERPOLATED. Other frames are unchanged."""
    known = np.flatnonzero(traj.tracked)
    cand = np.flatnonzero(skipped & traj.lost)
    nxt = np.searchsorted(known, cand)
    ok = (nxt > 0) & (nxt < len(known))
    cand, nxt = cand[ok], nxt[ok]
    a, b = known[nxt - 1], known[nxt]
    ok = b - a <= max_gap
    cand, a, b = cand[ok], a[ok], b[ok]
    if not len(cand):
        return traj
    t = traj.t_s
    alpha = (t[cand] - t[a]) / (t[b] - t[a])
    T = traj.T_wc.copy()
    ra, rb = Rotation.from_matrix(T[a, :3, :3]), Rotation.from_matrix(T[b, :3, :3])
    rot = ra * Rotation.from_rotvec(alpha[:, None] * (ra.inv() * rb).as_rotvec())
    T[cand] = np.eye(4)
    T[cand, :3, :3] = rot.as_matrix()
    T[cand, :3, 3] = (1 - alpha[:, None]) * T[a, :3, 3] + alpha[:, None] * T[b, :3, 3]
    lost, state = traj.lost.copy(), traj.state.copy()
    lost[cand] = False
    state[cand] = STATE_INTERPOLATED
    return Trajectory(traj.frame_idx, traj.t_s, state, lost, traj.keyframe, T)


def tum_text(traj: Trajectory) -> str:
    q = traj.quat_xyzw
    rows = [
        f"{traj.t_s[i]:.6f} " + " ".join(f"{v:.9f}" for v in (*traj.T_wc[i, :3, 3], *q[i]))
        for i in range(len(traj))
        if not traj.lost[i]
    ]
    return "\n".join(rows) + ("\n" if rows else "")


def write_trajectory(traj: Trajectory, csv_path: Path, tum_path: Path) -> None:
    write_trajectory_csv(traj, csv_path)
    write_atomic(tum_path, tum_text(traj).encode())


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
        T[idx[near]] = pose_matrices(rows[near, 1:4], rows[near, 4:8])
        lost[idx[near]] = False
    state = np.where(lost, STATE_LOST, STATE_OK)
    return Trajectory(np.arange(n), frame_times.copy(), state, lost, np.zeros(n, bool), T)
