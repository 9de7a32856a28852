"""A fully processed synthetic session, for the export tests, the benchmark and the demo.

The raw session (MCAP with tactile frames, GoPro chapters) comes from
`synth.gopro_session.generate_session` and goes through the real `process_session` (sync,
episodes). The outputs of the stages built elsewhere are then written as their file
contracts give them, from a known truth:

- `derived/gripper_width.npz` (`t_s`, `width_m`, `width_interp_m`, `detected`): a width
  that opens and closes over each episode, detected in every other frame;
- `derived/slam/camera_trajectory.csv` (UMI's columns), one row per GoPro frame: a camera
  moving on a known path, with the frames of `lost_frames` marked lost;
- `derived/slam/slam.json` (in the table tag's world frame unless told otherwise) and
  `derived/filter.json`.

Two grippers recorded at once (the bimanual export's tests): give each its own
`SessionSpec.device_id`, a `start_offset_s` and a `camera_pose` of its own.
"""

from __future__ import annotations

import csv
import io
import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from server.pipeline import derived
from server.pipeline.process import process_session
from server.pipeline.trajectory import COLUMNS
from server.pipeline.video import frame_times, probe_chapters, session_gopro_files
from shared.manifest import write_atomic
from synth.gopro_session import SessionSpec, SyntheticSession, generate_session

# GoPro video time (N,) -> camera-to-world position (N,3) and rotation vector (N,3)
Pose = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]

EXPORT_SPEC = SessionSpec(
    seed=21,
    duration_s=30.0,
    phase_s=8.0,
    drift_ppm=40.0,
    episodes=((9.5, 12.0), (13.0, 17.5), (18.0, 20.0)),
    chapter_frames=900,  # the second episode crosses into the second chapter
)


@dataclass
class ProcessedSession:
    synthetic: SyntheticSession
    session_dir: Path
    frame_t_s: np.ndarray  # GoPro video time of every frame
    invalid: set[int] = field(default_factory=set)  # episodes the filter refused
    camera_pose: Pose | None = None  # GoPro time -> camera-to-world (None: true_camera_pose)

    def __post_init__(self) -> None:
        if self.camera_pose is None:
            self.camera_pose = true_camera_pose

    @property
    def session_id(self) -> str:
        return self.session_dir.name

    @property
    def derived(self) -> Path:
        return self.session_dir / "derived"


def true_width_m(t_s: np.ndarray) -> np.ndarray:
    """The synthetic gripper width at GoPro time `t_s` (metres, 0.02 to 0.09)."""
    return 0.055 + 0.035 * np.sin(np.asarray(t_s) * 1.3)


def true_camera_pose(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world position (N,3) and rotation vector (N,3) at GoPro time `t_s`."""
    t = np.asarray(t_s, np.float64)
    pos = np.stack([0.3 * np.cos(0.4 * t), 0.2 * np.sin(0.4 * t), 0.5 + 0.05 * t], axis=1)
    rotvec = np.stack([0.1 * np.sin(t), 0.2 * np.cos(0.5 * t), 0.3 + 0.02 * t], axis=1)
    return pos, rotvec


def build_processed_session(
    root: Path,
    spec: SessionSpec = EXPORT_SPEC,
    *,
    invalid: tuple[int, ...] = (2,),
    lost_frames: tuple[int, ...] = (),
    scale_source: str = "imu",
    camera_pose: Pose | None = None,
    world_frame: str = "table_tag",
) -> ProcessedSession:
    """Generate, process and complete a session under `root/sessions/<id>`.

    `invalid`: episodes the filter marks invalid; `lost_frames`: GoPro frame indices whose
    SLAM pose is lost; `camera_pose`: the true camera path (default `true_camera_pose`);
    `world_frame`: what `slam.json` says the trajectory's frame is.
    """
    synthetic = generate_session(root, spec)
    process_session(synthetic.session_dir)
    raw = synthetic.session_dir / "raw"
    t_s = frame_times(probe_chapters(session_gopro_files(raw)))
    done = ProcessedSession(synthetic, synthetic.session_dir, t_s, set(invalid), camera_pose)
    write_stage_outputs(done, set(lost_frames), scale_source, world_frame)
    return done


def copy_processed_session(src: ProcessedSession, root: Path) -> ProcessedSession:
    """A private copy of a processed session under another data root."""
    dst = Path(root) / "sessions" / src.session_id
    shutil.copytree(src.session_dir, dst)
    return ProcessedSession(src.synthetic, dst, src.frame_t_s, set(src.invalid), src.camera_pose)


def _episodes(session: ProcessedSession) -> list[dict]:
    return json.loads((session.derived / derived.EPISODES_JSON).read_text())


def write_stage_outputs(
    session: ProcessedSession, lost: set[int], scale_source: str, world_frame: str = "table_tag"
) -> None:
    episodes = _episodes(session)
    _write_gripper(session, episodes)
    _write_trajectory(session, lost)
    per_episode = []
    for e in episodes:
        frames = range(e["gopro_first_frame"], e["gopro_last_frame"] + 1)
        n_lost = sum(f in lost for f in frames)
        per_episode.append(
            {
                "index": e["index"],
                "frames": len(frames),
                "tracked": len(frames) - n_lost,
                "lost": n_lost,
                "scale_source": scale_source,
            }
        )
    slam = {
        "mode": "synthetic",
        "scale_source": scale_source,
        "world_frame": world_frame,
        "episodes": per_episode,
    }
    write_atomic(session.derived / derived.SLAM_JSON, json.dumps(slam, indent=2).encode())
    write_filter(session, episodes)


def write_filter(session: ProcessedSession, episodes: list[dict] | None = None) -> None:
    episodes = episodes if episodes is not None else _episodes(session)
    rows = [
        {
            "index": e["index"],
            "valid": e["index"] not in session.invalid,
            "reason": "synthetic: marked invalid" if e["index"] in session.invalid else "",
            "frames": e["gopro_last_frame"] - e["gopro_first_frame"] + 1,
        }
        for e in episodes
    ]
    valid = [r for r in rows if r["valid"]]
    body = {
        "episodes": rows,
        "stats": {
            "raw": len(rows),
            "valid": len(valid),
            "mean_length_frames": float(np.mean([r["frames"] for r in valid])) if valid else 0.0,
        },
        "thresholds": {"max_lost_frames": 10},
    }
    write_atomic(session.derived / derived.FILTER_JSON, json.dumps(body, indent=2).encode())


def _write_gripper(session: ProcessedSession, episodes: list[dict]) -> None:
    idx = np.concatenate(
        [np.arange(e["gopro_first_frame"], e["gopro_last_frame"] + 1) for e in episodes]
    )
    t = session.frame_t_s[idx]
    detected = idx % 2 == 0
    width = np.where(detected, true_width_m(t), np.nan)
    interp = np.interp(t, t[detected], width[detected])
    buf = io.BytesIO()
    np.savez(buf, t_s=t, width_m=width, width_interp_m=interp, detected=detected)
    write_atomic(session.derived / derived.GRIPPER_WIDTH_NPZ, buf.getvalue())


def _write_trajectory(session: ProcessedSession, lost: set[int]) -> None:
    t = session.frame_t_s
    pos, rotvec = session.camera_pose(t)
    quat = Rotation.from_rotvec(rotvec).as_quat()  # x, y, z, w
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(COLUMNS)
    for i in range(len(t)):
        is_lost = i in lost
        p = (0.0, 0.0, 0.0) if is_lost else pos[i]
        q = (0.0, 0.0, 0.0, 0.0) if is_lost else quat[i]
        writer.writerow(
            [i, f"{t[i]:.6f}", 1 if is_lost else 2, is_lost, i % 10 == 0]
            + [f"{v:.9f}" for v in (*p, *q)]
        )
    (session.derived / derived.SLAM_DIR).mkdir(parents=True, exist_ok=True)
    write_atomic(session.derived / derived.SLAM_TRAJECTORY_CSV, out.getvalue().encode())
