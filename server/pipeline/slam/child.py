"""The child process that runs ORB-SLAM3 (`python -m server.pipeline.slam.child_main JOB.json`).

ORB-SLAM3 ends its process on some inputs (exit(-1) on a bad vocabulary header, SIGABRT
in preintegration), so it never runs in the server or a job worker: `runner` starts this
module with the working directory set to a work folder, where it writes `result.npz`
(per fed frame: index, time, tracking state, online camera-to-world pose, tag sightings),
ORB-SLAM3's saved trajectories (`trajectory.txt`, `keyframes.txt`, EuRoC format) and the
atlas (`map_atlas.osa`). It prints `PROGRESS done total` lines on stdout.
"""

from __future__ import annotations

import io
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel

RESULT = "result.npz"
SAVED_TRAJECTORY = "trajectory.txt"
SAVED_KEYFRAMES = "keyframes.txt"
ATLAS_NAME = "map_atlas"  # ORB-SLAM3 writes ./map_atlas.osa
TRACKED_MARK = "TRACKING SAVED"  # printed once the results are on disk, before shutdown


class ChildJob(BaseModel):
    vocabulary: str
    settings: str
    inertial: bool
    videos: list[str]
    frames: list[int]  # frame indices (over the whole video) to track, in order
    size: tuple[int, int]
    intrinsics: dict
    mask: dict  # mask_for keywords
    imu_npz: str | None = None
    tag_id: int = 13
    tag_m: float = 0.16
    tag_dictionary: int = 0
    tag_every: int = 4


def _frames(job: ChildJob, times: np.ndarray, chapters):
    """(index, time, grey frame at SLAM size) of the wanted frames, in order."""
    from server.pipeline.video import iter_gray_frames

    wanted = np.asarray(job.frames)
    spans = []
    # consecutive runs of wanted frames become decode spans (skipping the sync phases)
    breaks = np.flatnonzero(np.diff(wanted) > 30) + 1
    for run in np.split(wanted, breaks):
        if len(run):
            spans.append((times[run[0]] - 1e-4, times[run[-1]] + 1e-4))
    want = set(wanted.tolist())
    for frame in iter_gray_frames(chapters, spans=spans):
        i = int(np.clip(np.searchsorted(times, frame.time_s - 1e-4), 0, len(times) - 1))
        if i in want:
            gray = frame.gray
            if gray.shape[1] != job.size[0] or gray.shape[0] != job.size[1]:
                gray = cv2.resize(gray, job.size, interpolation=cv2.INTER_AREA)
            yield i, float(times[i]), gray


def run(job: ChildJob) -> None:
    import pyorbslam3 as pos

    from server.pipeline.gripper import fisheye_for
    from server.pipeline.slam.imu import load_imu, samples_between
    from server.pipeline.slam.masks import mask_for, paint
    from server.pipeline.slam.tag import detector, tag_pose
    from server.pipeline.video import frame_times, probe_chapters

    chapters = probe_chapters([Path(v) for v in job.videos])
    times = frame_times(chapters)
    cam = fisheye_for(job.intrinsics, job.size)
    mask = mask_for(cam, **job.mask)
    det = detector(job.tag_dictionary)
    imu = load_imu(Path(job.imu_npz)) if job.inertial and job.imu_npz else None
    sensor = pos.Sensor.IMU_MONOCULAR if imu is not None else pos.Sensor.MONOCULAR
    slam = pos.Slam(job.vocabulary, job.settings, sensor)
    n = len(job.frames)
    loop_start = time.monotonic()
    idx, ts, states, poses, tag_idx, tag_T = [], [], [], [], [], []
    prev_t = None
    for k, (i, t, gray) in enumerate(_frames(job, times, chapters)):
        samples = None
        if imu is not None:
            samples = samples_between(imu, prev_t if prev_t is not None else t - 0.02, t)
        r = slam.track_monocular(np.ascontiguousarray(paint(gray, mask)), t, imu=samples)
        prev_t = t
        idx.append(i)
        ts.append(t)
        states.append(int(r.state))
        poses.append(r.pose_wc if r.pose_valid else np.full((4, 4), np.nan))
        if k % job.tag_every == 0:
            T = tag_pose(gray, det, job.tag_id, job.tag_m, cam)
            if T is not None:
                tag_idx.append(i)
                tag_T.append(T)
        if k % 20 == 0:
            print(f"PROGRESS {k} {n}", flush=True)
    loop_s = time.monotonic() - loop_start
    # ORB-SLAM3 sometimes dies while saving the atlas in shutdown(): save the trajectories
    # and the per-frame results first (once local mapping has settled), then shut down.
    time.sleep(1.0)
    try:
        slam.save_trajectory_euroc(SAVED_TRAJECTORY)
        slam.save_keyframe_trajectory_euroc(SAVED_KEYFRAMES)
    except RuntimeError:  # no map with keyframes (nothing tracked): every frame is lost
        Path(SAVED_TRAJECTORY).unlink(missing_ok=True)
    buf = io.BytesIO()
    np.savez(
        buf,
        frame_idx=np.asarray(idx, np.int64),
        t_s=np.asarray(ts, np.float64),
        state=np.asarray(states, np.int64),
        T_wc=np.asarray(poses, np.float64).reshape(-1, 4, 4),
        tag_frame_idx=np.asarray(tag_idx, np.int64),
        T_cam_tag=np.asarray(tag_T, np.float64).reshape(-1, 4, 4),
        inertial=np.asarray(imu is not None),
        loop_s=np.asarray(loop_s),
    )
    Path(RESULT + ".part").write_bytes(buf.getvalue())
    Path(RESULT + ".part").replace(RESULT)
    print(TRACKED_MARK, flush=True)
    slam.shutdown()  # saves the atlas
    print(f"PROGRESS {n} {n}", flush=True)


def main() -> None:
    run(ChildJob.model_validate_json(Path(sys.argv[1]).read_bytes()))
