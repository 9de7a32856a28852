"""The GoPro IMU (`derived/gopro_imu.npz` of the `imu` stage) as ORB-SLAM3 wants it.

ORB-SLAM3 preintegrates the samples handed over with each frame; they must be exactly
those in (previous frame time, frame time], or preintegration gets dt = 0 and aborts. The
samples are checked first: a wrong rate, gaps or non-finite values mean monocular SLAM
with a note saying why.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def load_imu(path: Path) -> np.ndarray:
    """(N, 7) rows [t, gx, gy, gz, ax, ay, az] in time order."""
    with np.load(path) as d:
        t, gyro, accel = d["t_s"], d["gyro"], d["accel"]
    rows = np.column_stack([t, gyro, accel]).astype(np.float64)
    return rows[np.argsort(rows[:, 0], kind="stable")]


def imu_problem(
    rows: np.ndarray, span: tuple[float, float], rate_hz: tuple[float, float], max_gap_s: float
) -> str | None:
    """Why these samples cannot drive inertial SLAM over `span` (video s), or None."""
    if len(rows) < 10:
        return f"{len(rows)} IMU samples"
    if not np.isfinite(rows).all():
        return "IMU samples hold NaN or infinite values"
    t = rows[:, 0]
    dt = np.diff(t)
    if (dt <= 0).any():
        return f"{int((dt <= 0).sum())} IMU samples repeat or go back in time"
    rate = (len(t) - 1) / (t[-1] - t[0])
    if not rate_hz[0] <= rate <= rate_hz[1]:
        return f"IMU rate {rate:.0f} Hz outside {rate_hz[0]:.0f}-{rate_hz[1]:.0f} Hz"
    if t[0] > span[0] + max_gap_s or t[-1] < span[1] - max_gap_s:
        return f"IMU covers {t[0]:.2f}-{t[-1]:.2f} s, the frames {span[0]:.2f}-{span[1]:.2f} s"
    if dt.max() > max_gap_s:
        i = int(dt.argmax())
        return f"IMU gap of {dt[i] * 1e3:.0f} ms at {t[i]:.2f} s (limit {max_gap_s * 1e3:.0f} ms)"
    return None


def imu_rate(rows: np.ndarray) -> float:
    return float((len(rows) - 1) / (rows[-1, 0] - rows[0, 0]))


def samples_between(rows: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """The rows with t0 < t <= t1."""
    t = rows[:, 0]
    return rows[np.searchsorted(t, t0, "right") : np.searchsorted(t, t1, "right")]
