"""`--format lerobot`: a LeRobot v3.0 dataset folder.

- `meta/info.json` (codebase_version v3.0), `meta/stats.json`, `meta/tasks.parquet`,
  `meta/episodes/chunk-CCC/file-FFF.parquet`, `data/chunk-CCC/file-FFF.parquet`,
  `videos/<camera key>/chunk-CCC/file-FFF.mp4` (H.264); data, video and episode files roll
  over to the next file (and chunk, every `chunks_size` files) past `data_files_size_in_mb`
  (data, episodes) and `video_files_size_in_mb`, at episode boundaries, by LeRobot 0.4's
  own rules;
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
MB = 1024**2  # LeRobot's megabyte (lerobot.datasets.utils.get_file_size_in_mb)
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_BUFFER = 10  # LeRobot's metadata_buffer_size: episode rows written 10 at a time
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


def next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    """LeRobot's `update_chunk_file_indices`: the next file, in the next chunk when full."""
    return (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)


class _Data:
    """The frames' rows, one parquet row group per episode, rolled over as LeRobot's
    `_save_episode_data` does: before an episode, when the current file's size plus the
    episode at the file's mean bytes per frame reaches `data_files_size_in_mb`."""

    def __init__(self, root: Path, options: ExportOptions) -> None:
        self.root, self.options = root, options
        self.chunk = self.file = 0
        self.writer = None
        self.file_frames = 0

    def _path(self) -> Path:
        return self.root / DATA_PATH.format(chunk_index=self.chunk, file_index=self.file)

    def append(self, table) -> dict:
        import pyarrow.parquet as pq

        if self.writer is not None:
            size = self._path().stat().st_size / MB
            per_frame = size / self.file_frames if self.file_frames else 0.0
            if size + per_frame * table.num_rows >= self.options.data_files_size_in_mb:
                self.close()
                self.chunk, self.file = next_file(self.chunk, self.file, self.options.chunks_size)
        if self.writer is None:
            self._path().parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(
                self._path(), schema=table.schema, compression="snappy", use_dictionary=True
            )
            self.file_frames = 0
        self.writer.write_table(table)
        self.file_frames += table.num_rows
        return {"data/chunk_index": self.chunk, "data/file_index": self.file}

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def write_data(root: Path, states: list[np.ndarray], fps: int, options: ExportOptions):
    """The data files; returns per episode its `data/` location, and the stats."""
    import pyarrow as pa  # the export extra

    data, where, start = _Data(root, options), [], 0
    try:
        for i, state in enumerate(states):
            n = len(state)
            frame_index = np.arange(n)
            table = pa.table(
                {
                    "observation.state": _fixed(state),
                    "action": _fixed(np.concatenate([state[1:], state[-1:]])),
                    "timestamp": pa.array((frame_index / fps).astype(np.float32)),
                    "frame_index": pa.array(frame_index.astype(np.int64)),
                    "episode_index": pa.array(np.full(n, i, np.int64)),
                    "index": pa.array(np.arange(start, start + n, dtype=np.int64)),
                    "task_index": pa.array(np.zeros(n, np.int64)),
                }
            )
            where.append(data.append(table))
            start += n
    finally:
        data.close()
    state = np.concatenate(states)
    action = np.concatenate([np.concatenate([s[1:], s[-1:]]) for s in states])
    frame_index = np.concatenate([np.arange(len(s)) for s in states])
    timestamp = (frame_index / fps).astype(np.float32)
    stats = {"observation.state": _vector_stats(state), "action": _vector_stats(action),
             "timestamp": _vector_stats(timestamp[:, None]),
             "frame_index": _vector_stats(frame_index[:, None].astype(np.float64)),
             "index": _vector_stats(np.arange(len(state), dtype=np.float64)[:, None])}  # fmt: skip
    return where, stats


class _Videos:
    """One MP4 per camera and file, rolled over as LeRobot's `_save_episode_video` does:
    an episode starts a new file when the current file's size plus the episode's reaches
    `video_files_size_in_mb` (sizes: the summed sizes of the pieces joined). An episode's
    pieces are joined once all of them are written, when its size is known."""

    def __init__(self, root: Path, names: list[str], fps: int, options: ExportOptions) -> None:
        self.root, self.fps, self.options = root, fps, options
        self.where = {n: (0, 0) for n in names}  # chunk, file
        self.bytes = dict.fromkeys(names, 0)
        self.joiners = {n: self._open(n) for n in names}

    def _open(self, name: str) -> VideoJoiner:
        chunk, file = self.where[name]
        rel = VIDEO_PATH.format(video_key=CAMERA_KEYS[name], chunk_index=chunk, file_index=file)
        return VideoJoiner(self.root / rel, self.fps)

    def add_episode(self, name: str, pieces: list[tuple[Path, int]]) -> dict:
        """Join one episode's pieces (path, frames) of camera `name`; returns its entries."""
        size = sum(p.stat().st_size for p, _ in pieces)
        j = self.joiners[name]
        if j.frames and (self.bytes[name] + size) / MB >= self.options.video_files_size_in_mb:
            j.close()
            self.where[name] = next_file(*self.where[name], self.options.chunks_size)
            self.bytes[name] = 0
            j = self.joiners[name] = self._open(name)
        start = j.frames
        for path, count in pieces:
            j.append(path, count)
        self.bytes[name] += size
        key = CAMERA_KEYS[name]
        chunk, file = self.where[name]
        return {f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": file,
                f"videos/{key}/from_timestamp": start / self.fps,
                f"videos/{key}/to_timestamp": j.frames / self.fps}  # fmt: skip

    def close(self) -> None:
        for j in self.joiners.values():
            j.close()


def write_lerobot(
    plan: ExportPlan, dest: Path, scratch: Path, options: ExportOptions, progress: Progress
) -> ExportStats:
    fps = round(plan.fps)
    names = ["gopro", *tactile_names(plan)]
    sizes = {n: options.image_size if n == "gopro" else options.tactile_size for n in names}
    task = task_of(plan, options)
    data_where, stats = write_data(dest, _states(plan), fps, options)
    progress(0.0, "copying tactile frames")
    spool = spool_tactile(plan, scratch)
    per_episode = plan_blocks(plan, spool, scratch, names[1:])
    sink = Sink("mp4", directory=str(scratch), fps=fps)
    videos = _Videos(dest, names, fps, options)
    pixels = {n: np.zeros((4, 3)) for n in names}
    for acc in pixels.values():
        acc[2], acc[3] = np.inf, -np.inf
    rows, done, start = [], 0, 0
    try:
        blocks = iter(render_blocks([b for bs in per_episode for b in bs],
                                    settings_of(options), sink, options.workers))  # fmt: skip
        for i, (e, bs) in enumerate(zip(plan.episodes, per_episode, strict=True)):
            pieces: dict[str, list[tuple[Path, int]]] = {n: [] for n in names}
            for _ in bs:
                out = next(blocks)
                for n, piece in out.pieces.items():
                    pieces[n].append((Path(piece), out.count))
                    acc = pixels[n]
                    acc[:2] += out.pixel_stats[n][:2]
                    acc[2] = np.minimum(acc[2], out.pixel_stats[n][2])
                    acc[3] = np.maximum(acc[3], out.pixel_stats[n][3])
                done += out.count
                progress(done / plan.frames, f"{done} of {plan.frames} frames")
            row = _episode_row(i, len(e), start, task) | data_where[i]
            for n in names:
                row |= videos.add_episode(n, pieces[n])
            rows.append(row)
            start += len(e)
    finally:
        videos.close()
    for n in names:
        w, h = sizes[n]
        sampled = plan.frames * len(range(0, w, 4)) * len(range(0, h, 4))
        stats[CAMERA_KEYS[n]] = _pixel_stats(pixels[n], sampled, plan.frames)
    _write_meta(dest, plan, rows, task, features(sizes, fps), stats, fps, options)
    keys = ["observation.state", "action", *(CAMERA_KEYS[n] for n in names)]
    return ExportStats(episodes=len(plan.episodes), frames=plan.frames, keys=keys)


def _episode_row(index: int, length: int, start: int, task: str) -> dict:
    return {
        "episode_index": index,
        "tasks": [task],
        "length": length,
        "dataset_from_index": start,
        "dataset_to_index": start + length,
        "meta/episodes/chunk_index": 0,
        "meta/episodes/file_index": 0,
    }


def write_episodes(root: Path, rows: list[dict], options: ExportOptions) -> None:
    """`meta/episodes/`, as LeRobot's `_save_episode_metadata` writes it: rows go to the
    current file's ParquetWriter 10 at a time; before each episode after the first, once
    the current file exists on disk, when its size plus its size per episode (LeRobot's
    average: the size over the previous episode's index) times the new episode's length
    (frames) reaches `data_files_size_in_mb`, the buffered rows go to the current file and
    the episode starts the next one. Sets each row's `meta/episodes/chunk_index` and
    `file_index`."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    where, writer, buffer = (0, 0), None, []

    def path() -> Path:
        return root / EPISODES_PATH.format(chunk_index=where[0], file_index=where[1])

    def flush() -> None:
        nonlocal writer
        if buffer:
            table = pa.Table.from_pylist(buffer)
            if writer is None:
                path().parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(
                    path(), schema=table.schema, compression="snappy", use_dictionary=True
                )
            writer.write_table(table)
            buffer.clear()

    try:
        for i, row in enumerate(rows):
            if i > 0 and path().exists():
                size = path().stat().st_size / MB
                previous = rows[i - 1]["episode_index"]
                per_episode = size / previous if previous > 0 else 0.0
                if size + per_episode * row["length"] >= options.data_files_size_in_mb:
                    flush()
                    if writer is not None:
                        writer.close()
                    writer = None
                    where = next_file(*where, options.chunks_size)
            row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = where
            buffer.append(row)
            if len(buffer) >= EPISODES_BUFFER:
                flush()
        flush()
    finally:
        if writer is not None:
            writer.close()


def _write_meta(root: Path, plan, rows, task, feats, stats, fps, options) -> None:
    import pandas as pd

    meta = root / "meta"
    write_episodes(root, rows, options)
    pd.DataFrame({"task_index": [0]}, index=[task]).to_parquet(meta / "tasks.parquet")
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "vitamin_gripper",
        "total_episodes": len(rows),
        "total_frames": plan.frames,
        "total_tasks": 1,
        "chunks_size": options.chunks_size,
        "data_files_size_in_mb": _number(options.data_files_size_in_mb),
        "video_files_size_in_mb": _number(options.video_files_size_in_mb),
        "fps": fps,
        "splits": {"train": f"0:{len(rows)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": feats,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    (meta / "stats.json").write_text(json.dumps(stats, indent=4))


def _number(x: float) -> int | float:
    return int(x) if float(x).is_integer() else x  # LeRobot writes integers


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
