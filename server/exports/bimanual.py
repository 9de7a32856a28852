"""Two grippers recorded at once: UMI's bimanual layout (robot0/camera0, robot1/camera1).

The rules are those of UMI's `scripts_slam_pipeline/06_generate_dataset_plan.py`, on the
Pis' session clocks instead of the GoPros' own (docs/exports.md, "Bimanual"):

- the sessions come from exactly two devices (the manifests' `device_id`), and both SLAM
  trajectories must be in the table tag's frame (`slam.json` `world_frame: table_tag`),
  the one frame two separate SLAM runs share;
- an episode of one gripper and an episode of the other whose spans overlap on the session
  clock (each frame's `session_ns`) make one demo, from the later start to the earlier
  stop; an episode that overlaps none is reported and left out;
- robot1 is resampled onto robot0's GoPro frames: each gets camera1's frame nearest on the
  session clock, which must lie within half a frame, else the pair is left out;
- a step is valid where both grippers are tracked; `demo_start_pose`/`demo_end_pose` are
  each gripper's poses at the demo's first and last valid step; valid runs shorter than
  `min_episode_frames` are dropped;
- robot0 is the right gripper and robot1 the left (UMI's rule: each camera's mean
  projection of the other camera's position onto its own right, forward x up in the tag
  frame; the lower one is the right gripper; a majority over the demos), unless
  `ExportOptions.robot0` names one.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from server.exports.errors import ExportError
from server.exports.plan import (
    ExportEpisode,
    SessionInputs,
    frame_table,
    left_out_reason,
    slice_episode,
    tactile_gap_mask,
    tcp_poses,
    tracked_frames,
    tracked_runs,
    whole_episode,
)
from server.exports.spec import EpisodeChoice, ExportOptions
from server.pipeline.episodes import EpisodeRecord

UP = np.array([0.0, 0.0, 1.0])  # the tag frame's z: out of the table


@dataclass
class Arm:
    """One gripper's episode before pairing: its frames and their session-clock times."""

    session: SessionInputs
    record: EpisodeRecord
    whole: ExportEpisode
    session_ns: np.ndarray
    tracked: np.ndarray

    @property
    def device(self) -> str:
        return self.session.manifest.device_id

    @property
    def name(self) -> str:
        return f"{self.session.session_id} episode {self.record.index}"


@dataclass
class Pair:
    ref: Arm  # robot0
    other: Arm  # robot1
    lo_ns: int  # the overlap on the session clock
    hi_ns: int


def pair_sessions(
    sessions: list[SessionInputs],
    which: EpisodeChoice,
    options: ExportOptions,
    dropped: list[str],
) -> tuple[list[ExportEpisode], list[SessionInputs], dict]:
    """The bimanual episodes (robot0's, each with its robot1 `partner`), the sessions in
    robot0, robot1 order, and the pairing report for the provenance."""
    devices = list(dict.fromkeys(s.manifest.device_id for s in sessions))
    if len(devices) != 2:
        raise ExportError(
            f"--bimanual needs the sessions of exactly two grippers (device ids); got "
            f"{len(devices)}: {', '.join(devices)}"
        )
    _check_world_frame(sessions)
    arms = {d: _arms([s for s in sessions if s.manifest.device_id == d], dropped) for d in devices}
    pairs = _overlaps(arms[devices[0]], arms[devices[1]], dropped)
    if not pairs:
        raise ExportError(
            f"no episode of {devices[0]} overlaps one of {devices[1]} on the session clock "
            "(recorded at the same time? both Pis' clocks synced by chrony/NTP?)"
        )
    fps = sessions[0].fps
    robot0, order = _robot0(devices, pairs, options, fps)
    if robot0 != devices[0]:
        pairs = [Pair(p.other, p.ref, p.lo_ns, p.hi_ns) for p in pairs]
    rank = {id(a): i for i, a in enumerate(arms[robot0])}
    pairs.sort(key=lambda p: (rank[id(p.ref)], p.lo_ns))
    half_ns = 0.5e9 / fps
    episodes: list[ExportEpisode] = []
    report_pairs, report_episodes = [], []
    for p in pairs:
        name = f"pair {p.ref.name} + {p.other.name}"
        why = [
            f"{a.name}: {r}"
            for a in (p.ref, p.other)
            if (r := left_out_reason(a.session, a.record, which)) is not None
        ]
        if why:
            dropped.append(f"{name}: {'; '.join(why)}")
            continue
        rows, pick, dt = _match(p.ref, p.other, p.lo_ns, p.hi_ns)
        far = np.abs(dt) > half_ns
        if far.any():
            dropped.append(
                f"{name}: camera1 has no frame within half a frame ({half_ns / 1e6:.1f} ms) "
                f"of {int(far.sum())} of robot0's frames (up to {np.abs(dt).max() / 1e6:.1f} ms)"
            )
            continue
        built = _build(p, rows, pick, options, dropped, name)
        max_dt_ms = float(np.abs(dt).max() / 1e6)
        report_pairs.append(
            {
                "robot0": p.ref.name,
                "robot1": p.other.name,
                "overlap_s": (p.hi_ns - p.lo_ns) / 1e9,
                "max_match_dt_ms": max_dt_ms,
                "episodes": len(built),
            }
        )
        for e in built:
            report_episodes.append(
                {
                    "robot1_session": e.partner.session.session_id,
                    "robot1_source_episode": e.partner.source_index,
                    "robot1_first_gopro_frame": int(e.partner.frames[0]),
                    "robot1_tactile_gap_frames": e.partner.tactile_gaps,
                }
            )
        episodes.extend(built)
    robot1 = next(d for d in devices if d != robot0)
    ordered = [s for d in (robot0, robot1) for s in sessions if s.manifest.device_id == d]
    report = {
        "robot0_device": robot0,
        "robot1_device": robot1,
        "order": order,
        "clock": "session clock (each Pi's own; they must agree: chrony/NTP)",
        "match_tolerance_ms": half_ns / 1e6,
        "pairs": report_pairs,
        "episodes": report_episodes,
    }
    return episodes, ordered, report


def _check_world_frame(sessions: list[SessionInputs]) -> None:
    bad = [
        f"session {s.session_id}: SLAM world frame is "
        f"{(s.slam or {}).get('world_frame') or 'not recorded'}, not the table tag's"
        for s in sessions
        if (s.slam or {}).get("world_frame") != "table_tag"
    ]
    if bad:
        raise ExportError(
            "; ".join(bad) + " (the two grippers' poses are in one frame only when both "
            "SLAM runs saw the table tag)"
        )


def _arms(sessions: list[SessionInputs], dropped: list[str]) -> list[Arm]:
    out = []
    for s in sessions:
        for record in s.records:
            if record.frames_file is None:
                dropped.append(f"{s.session_id} episode {record.index}: no GoPro frames")
                continue
            table = frame_table(s, record)
            whole = whole_episode(s, record.index, table, dropped)
            if whole is None:
                continue
            tracked = tracked_frames(s.trajectory, whole.frames)
            out.append(Arm(s, record, whole, table["session_ns"].astype(np.int64), tracked))
    return out


def _overlaps(first: list[Arm], second: list[Arm], dropped: list[str]) -> list[Pair]:
    pairs = []
    for a in first:
        for b in second:
            lo = max(int(a.session_ns[0]), int(b.session_ns[0]))
            hi = min(int(a.session_ns[-1]), int(b.session_ns[-1]))
            if hi > lo:
                pairs.append(Pair(a, b, lo, hi))
    paired = {id(x) for p in pairs for x in (p.ref, p.other)}
    for arms, other in ((first, second), (second, first)):
        for a in arms:
            if id(a) not in paired:
                device = other[0].device if other else "the other gripper"
                dropped.append(
                    f"{a.name}: unpaired (no episode of {device} overlaps it on the session clock)"
                )
    return pairs


def _match(ref: Arm, other: Arm, lo_ns: int, hi_ns: int):
    """robot0's rows inside the overlap, the other's nearest row to each, and the time
    from robot0's frame to it (ns)."""
    rows = np.flatnonzero((ref.session_ns >= lo_ns) & (ref.session_ns <= hi_ns))
    t, ot = ref.session_ns[rows], other.session_ns
    k = np.searchsorted(ot, t)
    before, after = np.clip(k - 1, 0, len(ot) - 1), np.clip(k, 0, len(ot) - 1)
    pick = np.where(np.abs(ot[after] - t) < np.abs(ot[before] - t), after, before)
    return rows, pick, ot[pick] - t


def _robot0(devices: list[str], pairs: list[Pair], options: ExportOptions, fps: float):
    """Which device is robot0, and how that was decided."""
    if options.robot0 is not None:
        by_session = {p.ref.session.session_id: p.ref.device for p in pairs} | {
            p.other.session.session_id: p.other.device for p in pairs
        }
        device = options.robot0 if options.robot0 in devices else by_session.get(options.robot0)
        if device is None:
            raise ExportError(
                f"--robot0 {options.robot0}: not one of the devices ({', '.join(devices)}) "
                "nor of the paired sessions"
            )
        return device, f"given: --robot0 {options.robot0}"
    votes: Counter[str] = Counter()
    for p in pairs:
        right = _right_gripper(p, fps)
        if right is not None:
            votes[right] += 1
    if not votes:
        return devices[0], "no demo with both grippers tracked: the first device given"
    ranked = votes.most_common()
    if len(ranked) == 2 and ranked[0][1] == ranked[1][1]:
        return devices[0], f"right-to-left rule tied {dict(votes)}: the first device given"
    return ranked[0][0], f"UMI's right-to-left rule (right gripper per demo: {dict(votes)})"


def _right_gripper(p: Pair, fps: float) -> str | None:
    """UMI's heuristic on one demo: the device whose camera has the other on its left."""
    rows, pick, dt = _match(p.ref, p.other, p.lo_ns, p.hi_ns)
    ok = (np.abs(dt) <= 0.5e9 / fps) & p.ref.tracked[rows] & p.other.tracked[pick]
    if not ok.any():
        return None
    a = _camera_poses(p.ref, rows[ok])
    b = _camera_poses(p.other, pick[ok])
    proj_a = _mean_right_projection(*a, b[0])
    proj_b = _mean_right_projection(*b, a[0])
    if proj_a == proj_b:
        return None
    return p.ref.device if proj_a < proj_b else p.other.device


def _camera_poses(arm: Arm, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    traj, frames = arm.session.trajectory, arm.whole.frames[rows]
    return traj.position[frames], Rotation.from_quat(traj.quat_xyzw[frames]).as_matrix()


def _mean_right_projection(pos: np.ndarray, rot: np.ndarray, other_pos: np.ndarray) -> float:
    right = np.cross(rot[:, :, 2], UP)  # the camera's forward (z) x up
    return float(np.mean(np.sum(right * (other_pos - pos), axis=1)))


def _build(p: Pair, rows, pick, options: ExportOptions, dropped, name) -> list[ExportEpisode]:
    arms = (p.ref.whole.take(rows), p.other.whole.take(pick))
    tracked = p.ref.tracked[rows] & p.other.tracked[pick]
    if not tracked.any():
        dropped.append(f"{name}: no frame with both grippers tracked")
        return []
    poses, gaps = [], []
    for e in arms:
        pose = np.zeros((len(e), 6))
        pose[tracked] = tcp_poses(e.session.trajectory, e.frames[tracked], options.cam_to_tcp_m)
        poses.append(pose)
        gaps.append(tactile_gap_mask(e))
    first, last = np.flatnonzero(tracked)[[0, -1]]
    out = []
    for run in tracked_runs(tracked):
        n = run.stop - run.start
        if n < options.min_episode_frames:
            dropped.append(
                f"{name}: a run of {n} frames with both tracked (< {options.min_episode_frames})"
            )
            continue
        e0, e1 = (
            slice_episode(e, run, pose, first, last, int(g[run].sum()))
            for e, pose, g in zip(arms, poses, gaps, strict=True)
        )
        e0.partner = e1
        out.append(e0)
    return out
