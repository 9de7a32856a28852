"""Stage outputs written without running the stage, for tests of what reads them (the filter,
the session page): UMI's `camera_trajectory.csv` and a `slam.json` as the slam stage writes
them (docs/pipeline.md), the gripper stage's per-frame detections, and the episodes stage's
episodes with their frame tables."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from server.pipeline.derived import EPISODES_JSON, derived_dir, episode_frames_file, save_npz
from server.pipeline.episodes import EpisodeRecord
from server.pipeline.trajectory import COLUMNS
from shared.manifest import ClockInfo, SessionManifest, StreamInfo, write_manifest
from shared.topics import TACTILE_LEFT_IMAGE, TACTILE_RIGHT_IMAGE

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


@dataclass(frozen=True)
class EpisodeSpec:
    """An episode as the episodes stage would write it: `frames` GoPro frames from
    `first_frame`, and per tactile stream the time to its nearest frame (ms, one value or
    one per frame; None: the stream has no frames)."""

    first_frame: int
    frames: int
    aligned: bool = True
    reason: str = ""
    tactile_dt_ms: dict[str, float | np.ndarray | None] = field(default_factory=dict)


def write_episodes(
    session_dir: Path, specs: list[EpisodeSpec], fps: float = 59.94, tactile_fps: float = 30.0
) -> list[EpisodeRecord]:
    """`raw/session.json` (two tactile streams at `tactile_fps`), `derived/episodes.json` and
    the frame tables, for a GoPro video at `fps`."""
    raw, derived = Path(session_dir) / "raw", derived_dir(session_dir)
    streams = [
        StreamInfo(name=n, topic=t, width=320, height=240, fps=tactile_fps)
        for n, t in (("tactile_left", TACTILE_LEFT_IMAGE), ("tactile_right", TACTILE_RIGHT_IMAGE))
    ]
    manifest = SessionManifest(
        session_id="pi-synth-20261215T100000Z",
        device_id="pi-synth",
        started_at=datetime(2026, 12, 15, 10, tzinfo=UTC),
        clock=ClockInfo(realtime_minus_monotonic_ns=0),
        streams=streams,
    )
    raw.mkdir(parents=True, exist_ok=True)
    write_manifest(raw, manifest)
    records = []
    for i, spec in enumerate(specs):
        idx = np.arange(spec.first_frame, spec.first_frame + spec.frames)
        t = idx / fps
        table = {"gopro_frame": idx, "gopro_t_s": t, "session_ns": (t * 1e9).astype(np.int64)}
        for s in streams:
            dt = spec.tactile_dt_ms.get(s.name, 2.0)
            if dt is not None:
                table[f"{s.name}_index"] = np.arange(len(idx))
                table[f"{s.name}_dt_ms"] = np.broadcast_to(np.asarray(dt, np.float64), t.shape)
        save_npz(derived / episode_frames_file(i), **table)
        records.append(
            EpisodeRecord(
                index=i,
                start_ns=int(t[0] * 1e9),
                stop_ns=int(t[-1] * 1e9),
                gopro_start_s=float(t[0]),
                gopro_stop_s=float(t[-1]),
                valid=spec.aligned,
                reason=spec.reason,
                gopro_first_frame=int(idx[0]),
                gopro_last_frame=int(idx[-1]),
                gopro_chapters=[],
                streams={},
                frames_file=episode_frames_file(i),
            )
        )
    body = "[\n" + ",\n".join(r.model_dump_json(indent=2) for r in records) + "\n]\n"
    (derived / EPISODES_JSON).write_text(body)
    return records
