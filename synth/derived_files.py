"""Stage outputs written without running the stage, for tests of what reads them (the filter,
the session page): UMI's `camera_trajectory.csv` and a `slam.json` as the slam stage writes
them (docs/pipeline.md), and the gripper stage's per-frame detections."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from server.pipeline.derived import save_npz
from server.pipeline.trajectory import COLUMNS

Pose = Callable[[float], tuple[float, float, float]]


def circle(t_s: float) -> tuple[float, float, float]:
    """A 0.3 m circle at 0.2 Hz, bobbing 5 cm up and down."""
    a = 2 * math.pi * 0.2 * t_s
    return 0.3 * math.cos(a), 0.3 * math.sin(a), 0.05 * math.sin(3 * a)


def write_camera_trajectory(
    path: Path,
    frames: int,
    fps: float = 59.94,
    lost: Iterable[int] = (),
    missing: Iterable[int] = (),
    pose: Pose = circle,
) -> Path:
    """Frames 0..frames-1 tracked on `pose`, except `lost` (is_lost, zero pose, as ORB-SLAM3
    reports) and `missing` (no row, as for frames SLAM never saw)."""
    lost, missing = set(lost), set(missing)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [",".join(COLUMNS)]
    for i in range(frames):
        if i in missing:
            continue
        t = i / fps
        is_lost = i in lost
        x, y, z = (0.0, 0.0, 0.0) if is_lost else pose(t)
        q = (0.0, 0.0, 0.0, 1.0)
        state = 1 if is_lost else 2  # ORB-SLAM3: 2 = OK
        keyframe = (i % 10 == 0) and not is_lost
        lines.append(
            f"{i},{t:.6f},{state},{is_lost},{keyframe},{x:.6f},{y:.6f},{z:.6f},"
            + ",".join(f"{v:.6f}" for v in q)
        )
    path.write_text("\n".join(lines) + "\n")
    return path


def write_slam_json(path: Path, scale_source: str, episodes: dict[int, str] | None = None) -> Path:
    """`slam.json` with the fields the filter reads: `scale_source`, and per episode."""
    body = {
        "mode": "monocular-inertial" if scale_source == "imu" else "monocular",
        "scale_source": scale_source,
        "episodes": [{"index": i, "scale_source": s} for i, s in (episodes or {}).items()],
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(body, indent=2))
    return path


def write_gripper_detections(path: Path, t_s: np.ndarray, detected: np.ndarray) -> Path:
    """`gripper_width.npz` as the gripper stage writes it, 80 mm where detected."""
    t_s, detected = np.asarray(t_s, np.float64), np.asarray(detected, bool)
    width = np.where(detected, 0.08, np.nan)
    save_npz(
        path, t_s=t_s, width_m=width, width_interp_m=np.full_like(t_s, 0.08), detected=detected
    )
    return path
