"""`--format lerobot`: a LeRobot v3.0 dataset folder.

- `meta/info.json` (codebase_version v3.0), `meta/stats.json`, `meta/tasks.parquet`,
  `meta/episodes/chunk-000/file-000.parquet`, `data/chunk-000/file-NNN.parquet`,
  `videos/<camera key>/chunk-000/file-NNN.mp4` (H.264);
- `observation.state`: TCP position (3), rotation vector (3), gripper width (1), float32;
- `action`: the next frame's state, absolute (the last frame repeats its own); UMI's
  relative-action convention (each action relative to the current TCP pose) is the
  trainer's to apply, as UMI's dataset does when it reads absolute poses;
- cameras `observation.images.gopro`, `observation.images.tactile_left`,
  `observation.images.tactile_right`;
- fps is the GoPro's rounded to an integer (59.94 -> 60), as LeRobot's timestamps are
  frame_index / fps.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from server.exports.frames import Sink, plan_blocks, render_blocks, spool_tactile
from server.exports.images import settings_of, tactile_names
from server.exports.plan import ExportPlan
from server.exports.spec import ExportFormat, ExportOptions, ExportStats, Progress
from server.exports.video import CODEC, VideoJoiner

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
CAMERA_KEYS = {
    "gopro": "observation.images.gopro",
    "tactile_left": "observation.images.tactile_left",
    "tactile_right": "observation.images.tactile_right",
}
STATE_NAMES = ["x", "y", "z", "rx", "ry", "rz", "gripper_width"]
DEFAULT_TASK = "ViTaMIn demonstration"


def _states(plan: ExportPlan) -> list[np.ndarray]:
    return [np.concatenate([e.tcp_pose, e.width[:, None]], axis=1) for e in plan.episodes]


def task_of(plan: ExportPlan, options: ExportOptions) -> str:
    if options.task:
        return options.task
    extra = plan.sessions[0].manifest.model_extra or {}
    return str(extra.get("task") or DEFAULT_TASK)


def _video_feature(size: tuple[int, int], fps: int) -> dict:
    w, h = size
    return {
        "dtype": "video",
        "shape": [h, w, 3],
        "names": ["height", "width", "channels"],
        "info": {
            "video.height": h,
            "video.width": w,
            "video.codec": "h264",
            "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False,
            "video.fps": fps,
            "video.channels": 3,
            "has_audio": False,
        },
    }


def features(cameras: dict[str, tuple[int, int]], fps: int) -> dict:
    vector = {"dtype": "float32", "shape": [7], "names": STATE_NAMES}
    out = {"observation.state": vector, "action": dict(vector)}
    out.update({CAMERA_KEYS[n]: _video_feature(size, fps) for n, size in cameras.items()})
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        dtype = "float32" if name == "timestamp" else "int64"
        out[name] = {"dtype": dtype, "shape": [1], "names": None}
    return out


def _vector_stats(x: np.ndarray) -> dict:
    return {
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "count": [len(x)],
    }


def _pixel_stats(acc: np.ndarray, pixels: int, frames: int) -> dict:
    mean = acc[0] / pixels
    std = np.sqrt(np.maximum(acc[1] / pixels - mean**2, 0))
    shape = lambda v: [[[float(c)]] for c in v]  # noqa: E731  (3, 1, 1), as LeRobot's
    return {"min": shape(acc[2]), "max": shape(acc[3]), "mean": shape(mean),
            "std": shape(std), "count": [frames]}  # fmt: skip


def _fixed(values: np.ndarray):
    import pyarrow as pa

    flat = pa.array(values.astype(np.float32).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])


def write_data(root: Path, plan: ExportPlan, states: list[np.ndarray], fps: int) -> dict:
    import pyarrow as pa  # the export extra
    import pyarrow.parquet as pq

    state = np.concatenate(states)
    action = np.concatenate([np.concatenate([s[1:], s[-1:]]) for s in states])
    frame_index = np.concatenate([np.arange(len(s)) for s in states])
    table = pa.table(
        {
            "observation.state": _fixed(state),
            "action": _fixed(action),
            "timestamp": pa.array((frame_index / fps).astype(np.float32)),
            "frame_index": pa.array(frame_index.astype(np.int64)),
            "episode_index": pa.array(
                np.concatenate([np.full(len(s), i) for i, s in enumerate(states)]).astype(np.int64)
            ),
            "index": pa.array(np.arange(len(state), dtype=np.int64)),
            "task_index": pa.array(np.zeros(len(state), np.int64)),
        }
    )
    path = root / DATA_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
    return {"observation.state": _vector_stats(state), "action": _vector_stats(action),
            "timestamp": _vector_stats(table["timestamp"].to_numpy()[:, None]),
            "frame_index": _vector_stats(frame_index[:, None].astype(np.float64)),
            "index": _vector_stats(np.arange(len(state), dtype=np.float64)[:, None])}  # fmt: skip


class _Videos:
    """One joined MP4 per camera, rolled to a new file at an episode boundary past 200 MB."""

    def __init__(self, root: Path, names: list[str], fps: int) -> None:
        self.root, self.fps = root, fps
        self.file_index = dict.fromkeys(names, 0)
        self.joiners = {n: self._open(n) for n in names}

    def _open(self, name: str) -> VideoJoiner:
        rel = VIDEO_PATH.format(video_key=CAMERA_KEYS[name], chunk_index=0,
                                file_index=self.file_index[name])  # fmt: skip
        return VideoJoiner(self.root / rel, self.fps)

    def start_episode(self) -> None:
        for n, j in self.joiners.items():
            if j.frames and j.path.stat().st_size > VIDEO_FILE_MB * 1e6:
                j.close()
                self.file_index[n] += 1
                self.joiners[n] = self._open(n)

    def close(self) -> None:
        for j in self.joiners.values():
            j.close()


def write_lerobot(
    plan: ExportPlan, dest: Path, scratch: Path, options: ExportOptions, progress: Progress
) -> ExportStats:
    fps = round(plan.fps)
    names = ["gopro", *tactile_names(plan)]
    sizes = {n: options.image_size if n == "gopro" else options.tactile_size for n in names}
    states = _states(plan)
    task = task_of(plan, options)
    stats = write_data(dest, plan, states, fps)
    progress(0.0, "copying tactile frames")
    spool = spool_tactile(plan, scratch)
    per_episode = plan_blocks(plan, spool, scratch, names[1:])
    sink = Sink("mp4", directory=str(scratch), fps=fps)
    videos = _Videos(dest, names, fps)
    pixels = {n: np.zeros((4, 3)) for n in names}
    for acc in pixels.values():
        acc[2], acc[3] = np.inf, -np.inf
    rows, done, start = [], 0, 0
    try:
        blocks = iter(render_blocks([b for bs in per_episode for b in bs],
                                    settings_of(options), sink, options.workers))  # fmt: skip
        for i, (e, bs) in enumerate(zip(plan.episodes, per_episode, strict=True)):
            videos.start_episode()
            row = _episode_row(i, len(e), start, task)
            for n, j in videos.joiners.items():
                row[f"videos/{CAMERA_KEYS[n]}/chunk_index"] = 0
                row[f"videos/{CAMERA_KEYS[n]}/file_index"] = videos.file_index[n]
                row[f"videos/{CAMERA_KEYS[n]}/from_timestamp"] = j.frames / fps
            for _ in bs:
                out = next(blocks)
                for n, piece in out.pieces.items():
                    videos.joiners[n].append(Path(piece), out.count)
                    acc = pixels[n]
                    acc[:2] += out.pixel_stats[n][:2]
                    acc[2] = np.minimum(acc[2], out.pixel_stats[n][2])
                    acc[3] = np.maximum(acc[3], out.pixel_stats[n][3])
                done += out.count
                progress(done / plan.frames, f"{done} of {plan.frames} frames")
            for n, j in videos.joiners.items():
                row[f"videos/{CAMERA_KEYS[n]}/to_timestamp"] = j.frames / fps
            rows.append(row)
            start += len(e)
    finally:
        videos.close()
    for n in names:
        w, h = sizes[n]
        sampled = plan.frames * len(range(0, w, 4)) * len(range(0, h, 4))
        stats[CAMERA_KEYS[n]] = _pixel_stats(pixels[n], sampled, plan.frames)
    _write_meta(dest, plan, rows, task, features(sizes, fps), stats, fps)
    keys = ["observation.state", "action", *(CAMERA_KEYS[n] for n in names)]
    return ExportStats(episodes=len(plan.episodes), frames=plan.frames, keys=keys)


def _episode_row(index: int, length: int, start: int, task: str) -> dict:
    return {
        "episode_index": index,
        "tasks": [task],
        "length": length,
        "data/chunk_index": 0,
        "data/file_index": 0,
        "dataset_from_index": start,
        "dataset_to_index": start + length,
        "meta/episodes/chunk_index": 0,
        "meta/episodes/file_index": 0,
    }


def _write_meta(root: Path, plan, rows, task, feats, stats, fps) -> None:
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    meta = root / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), root / EPISODES_PATH)
    pd.DataFrame({"task_index": [0]}, index=[task]).to_parquet(meta / "tasks.parquet")
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "vitamin_gripper",
        "total_episodes": len(rows),
        "total_frames": plan.frames,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": VIDEO_FILE_MB,
        "fps": fps,
        "splits": {"train": f"0:{len(rows)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": feats,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    (meta / "stats.json").write_text(json.dumps(stats, indent=4))


FORMAT = ExportFormat(
    name="lerobot",
    description=f"LeRobot {CODEBASE_VERSION} dataset (parquet + {CODEC} videos)",
    needs=("slam", "filter", "gripper"),
    default_episodes="valid",
    is_file=False,
    suffix="",
    write=write_lerobot,
    train_hint="LeRobot: lerobot-train --dataset.repo_id=local/<name> --dataset.root=<path> "
    "--policy.type=diffusion",
)
