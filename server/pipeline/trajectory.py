"""UMI's `camera_trajectory.csv` (`derived/slam/`, written by the slam stage or supplied by
the user): one row per GoPro frame SLAM saw, columns
`frame_idx,timestamp,state,is_lost,is_keyframe,x,y,z,q_x,q_y,q_z,q_w` (frame_idx = GoPro
frame index over the whole video from 0; timestamp = video time in s; pose = camera to
world, metres). A frame with no row is lost."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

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


@dataclass(frozen=True)
class Trajectory:
    frame_idx: np.ndarray  # int64, ascending
    t_s: np.ndarray
    lost: np.ndarray  # bool
    xyz: np.ndarray  # (N, 3)

    def lost_frames(self, first: int, last: int) -> int:
        """Frames first..last (inclusive) that are lost or have no row."""
        lo, hi = np.searchsorted(self.frame_idx, [first, last + 1])
        tracked = int((~self.lost[lo:hi]).sum())
        return (last - first + 1) - tracked


def read_trajectory(path: Path) -> Trajectory:
    """Read the CSV; raises ValueError when the columns are not UMI's."""
    rows = []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [
            c
            for c in ("frame_idx", "timestamp", "is_lost", "x", "y", "z")
            if c not in (reader.fieldnames or [])
        ]
        if missing:
            raise ValueError(f"{Path(path).name}: no column {', '.join(missing)} (UMI's columns)")
        for n, row in enumerate(reader, start=2):
            try:
                rows.append(
                    (
                        int(row["frame_idx"]),
                        float(row["timestamp"]),
                        row["is_lost"].strip().lower() in _TRUE,
                        float(row["x"]),
                        float(row["y"]),
                        float(row["z"]),
                    )
                )
            except (ValueError, AttributeError) as exc:
                raise ValueError(f"{Path(path).name} line {n}: {exc}") from exc
    rows.sort()
    a = np.asarray([r[:2] for r in rows], np.float64).reshape(-1, 2)
    return Trajectory(
        frame_idx=a[:, 0].astype(np.int64),
        t_s=a[:, 1],
        lost=np.asarray([r[2] for r in rows], bool),
        xyz=np.asarray([r[3:] for r in rows], np.float64).reshape(-1, 3),
    )
