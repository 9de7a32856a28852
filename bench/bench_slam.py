"""SLAM benchmark (issue 7): the `slam` stage on a rendered fisheye clip with a known path.

    python -m bench.bench_slam [--frames 900] [--blank-s 1.5] [--features 2000]
        [--frame-step 2] [--imu] [--atlas]

A textured room with the table tag, filmed at 960x720 and 59.94 fps along a hand-held
path, with a blank stretch (lens covered) 60 % of the way through; the vocabulary is
trained on a different room. Reported: the stage's tracking rate (child start, vocabulary
load and decode included) and ORB-SLAM3's own, against real time (59.94 fps) and
against PyAV decoding the same clip alone (the limit below SLAM), the tracked fraction
outside the blank stretch, and ATE (after a similarity fit, and as written in the tag's
frame) as % of the path length. The load average is printed: the machine may be shared,
so the child's CPU time per frame is printed too, with the rate two free cores would
allow at that cost (an estimate, not a measurement: it assumes both cores busy).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from server.pipeline.derived import SLAM_JSON, SLAM_TRAJECTORY_CSV
from server.pipeline.gripper import fisheye_for
from server.pipeline.slam import STAGE
from server.pipeline.slam.config import VOCAB_ENV, SlamConfig
from server.pipeline.slam.settings import SlamSettings, camera_to_body
from server.pipeline.slam.summary import SlamSummary
from server.pipeline.slam.vocab import build_vocabulary
from server.pipeline.stage import StageContext
from server.pipeline.trajectory import read_trajectory
from server.pipeline.video import iter_gray_frames, probe_chapters, session_gopro_files
from synth.gopro_session import SYNTHETIC_INTRINSICS
from synth.slam_scene import (
    ScenePath,
    ate,
    vocabulary_images,
    write_imu,
    write_slam_clip,
    write_slam_config,
)

SIZE = (960, 720)
REAL_TIME_FPS = 59.94


def decode_fps(session: Path) -> float:
    chapters = probe_chapters(session_gopro_files(session / "raw"))
    t0 = time.perf_counter()
    n = sum(1 for _ in iter_gray_frames(chapters))
    return n / (time.perf_counter() - t0)


def run(frames: int, blank_s: float, features: int, imu: bool, step: int, atlas: bool) -> None:
    cam = fisheye_for(SYNTHETIC_INTRINSICS, SIZE)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        vocab = root / "ORBvoc.txt"
        t0 = time.perf_counter()
        figures = build_vocabulary(vocabulary_images(cam), vocab)
        print(f"vocabulary: {figures['words']} words ({time.perf_counter() - t0:.0f} s)")
        session = root / "sessions" / "bench"
        write_slam_config(session, SYNTHETIC_INTRINSICS, SIZE)
        slam_yaml = session / "raw" / "slam" / "slam.yaml"
        slam_yaml.write_text(
            yaml.safe_dump(
                {
                    "settings": {"width": SIZE[0], "height": SIZE[1], "n_features": features},
                    "frame_step": step,
                    "save_atlas": atlas,
                }
            )
        )
        first = int(frames * 0.6)
        blank = ((first, first + round(blank_s * REAL_TIME_FPS)),)
        t0 = time.perf_counter()
        path = ScenePath(period_s=10.0)
        clip = write_slam_clip(session, cam, frames, blank=blank, path=path)
        print(f"clip: {frames} frames rendered in {time.perf_counter() - t0:.0f} s")
        if imu:  # what an IMU at UMI's camera-IMU transform measures (derived/gopro_imu.npz)
            write_imu(session, path, frames / REAL_TIME_FPS + 0.1, camera_to_body(SlamSettings()))
        limit = decode_fps(session)
        os.environ[VOCAB_ENV] = str(vocab)
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        try:
            STAGE.run(StageContext(session))
        finally:
            del os.environ[VOCAB_ENV]
        stage_s = time.perf_counter() - t0
        load1 = os.getloadavg()[0]
        s = SlamSummary.model_validate_json((session / "derived" / SLAM_JSON).read_bytes())
        traj = read_trajectory(session / "derived" / SLAM_TRAJECTORY_CSV)
        truth = clip.tag_frame_truth()
        rmse, path, scale = ate(traj.T_wc, truth)
        tracked = traj.tracked[~clip.blank].mean()
        direct = np.linalg.norm(traj.T_wc[traj.tracked, :3, 3] - truth[traj.tracked, :3, 3], axis=1)
        stage_fps = frames / stage_s
        video_fps = frames / s.timing["loop_s"]  # video frames covered per second of tracking
        cpu_ms = 1e3 * s.timing["process_cpu_s"] / frames
        print(f"mode {s.mode}, scale from {s.scale_source}, world {s.world_frame}")
        print(f"load average {load0:.1f} before, {load1:.1f} after ({os.cpu_count()} cores)")
        print(
            f"mapping (every {step}. frame, {features} features): stage {stage_fps:.1f} video "
            f"frames/s ({stage_fps / REAL_TIME_FPS:.2f}x real time {REAL_TIME_FPS}); tracking "
            f"loop {video_fps:.1f} video frames/s ({video_fps / REAL_TIME_FPS:.2f}x, "
            f"{s.tracking_fps:.1f} frames/s into ORB-SLAM3); PyAV decode alone {limit:.0f} frames/s"
        )
        per = {k[: -len("_cpu_s")]: 1e3 * v / s.fed_frames for k, v in s.timing.items()
               if k.endswith("_cpu_s") and k != "process_cpu_s"}  # fmt: skip
        print(
            "CPU ms per frame into ORB-SLAM3 (thread that ran it): "
            + ", ".join(f"{k} {v:.1f}" for k, v in per.items())
            + f"; whole child {1e3 * s.timing['process_cpu_s'] / s.fed_frames:.1f}"
        )
        print(
            f"CPU per video frame {cpu_ms:.1f} ms: 2 free cores would allow about "
            f"{2e3 / cpu_ms:.0f} video frames/s ({2e3 / cpu_ms / REAL_TIME_FPS:.2f}x real time)"
        )
        print(
            f"tracked: {tracked:.1%} of frames outside the blank stretch, "
            f"{traj.tracked[clip.blank].sum()} of {clip.blank.sum()} blank frames; "
            f"{s.maps} map(s), {s.map_resets} reset(s)"
        )
        print(
            f"ATE: {rmse * 100:.2f} cm = {100 * rmse / path:.2f} % of the {path:.2f} m path "
            f"after a similarity fit (scale {scale:.3f}); as written (tag frame, tag scale) "
            f"{np.sqrt((direct**2).mean()) * 100:.2f} cm = "
            f"{100 * np.sqrt((direct**2).mean()) / path:.2f} %"
        )
        print("goals: ATE < 1 % of path, > 95 % tracked outside blanks, mapping >= 0.5x real time")
        for k, a in enumerate(s.attempts, 1):
            rms = "no tag" if a.tag_rms_m is None else f"tag RMS {100 * a.tag_rms_m:.2f} cm"
            kept = " (kept)" if a.kept else ""
            print(f"run {k}{kept}: {a.mode}, {a.tracked} tracked, {rms}, {a.seconds:.0f} s")
        for note in s.notes:
            print(f"note: {note}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=900)
    ap.add_argument("--blank-s", type=float, default=1.5)
    ap.add_argument("--features", type=int, default=2000)
    ap.add_argument(
        "--frame-step",
        type=int,
        default=SlamConfig().frame_step,
        help="track every n-th frame (default: the stage's)",
    )
    ap.add_argument("--imu", action="store_true", help="give the clip IMU samples (inertial)")
    ap.add_argument("--atlas", action="store_true", help="have ORB-SLAM3 save its atlas")
    args = ap.parse_args(argv or [])
    run(args.frames, args.blank_s, args.features, args.imu, args.frame_step, args.atlas)


if __name__ == "__main__":
    main(sys.argv[1:])
