"""Verification and index of an uploaded session: frames per stream, time range, drops,
frame rate over time and a thumbnail per stream, written to `derived/index.json`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import simplejpeg
from pydantic import BaseModel, Field

from server.pipeline.derived import INDEX_JSON, THUMBS_DIR
from server.pipeline.stage import Progress
from shared.manifest import SessionManifest, read_manifest, write_atomic
from shared.mcapio import ScanResult, iter_records, read_episode_events, read_images

log = logging.getLogger(__name__)

THUMB_WIDTH = 240


class StreamIndex(BaseModel):
    name: str
    topic: str
    frames: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    fps_nominal: float
    fps_measured: float | None = None
    drops_reported: int = Field(0, description="drops the recorder counted (manifest)")
    gaps_detected: int = Field(0, description="frames missing judged by the timestamps")
    rate: list[tuple[float, float]] = Field(default_factory=list, description="(t_s, fps)")
    thumbnail: str | None = None


class SegmentIndex(BaseModel):
    file: str
    messages: int
    chunks: int
    complete: bool
    error: str | None = None


class SessionIndex(BaseModel):
    session_id: str
    streams: list[StreamIndex]
    segments: list[SegmentIndex]
    episode_events: int
    first_ns: int | None
    last_ns: int | None
    problems: list[str]

    @property
    def ok(self) -> bool:
        return not self.problems


class _StreamScan:
    def __init__(self) -> None:
        self.times: list[int] = []
        self.thumb: bytes | None = None


def index_session(
    raw_dir: Path, derived_dir: Path, progress: Progress | None = None
) -> SessionIndex:
    """Read every segment of `raw_dir`, write thumbnails and `index.json` into `derived_dir`."""
    manifest = read_manifest(raw_dir)
    by_topic = {s.topic: _StreamScan() for s in manifest.streams}
    segments, problems, events = [], [], 0
    for i, seg in enumerate(manifest.segments):
        if progress:
            progress(i / max(1, len(manifest.segments)), f"reading {seg.file}")
        segments.append(_scan_segment(raw_dir / seg.file, by_topic, problems))
        if segments[-1].complete:
            events += len(read_episode_events(raw_dir / seg.file))
    thumbs = derived_dir / THUMBS_DIR
    thumbs.mkdir(parents=True, exist_ok=True)
    streams = [_stream_index(s, by_topic[s.topic], thumbs) for s in manifest.streams]
    problems += [f"stream {s.name} has no frames" for s in streams if s.frames == 0]
    index = SessionIndex(
        session_id=manifest.session_id,
        streams=streams,
        segments=segments,
        episode_events=events,
        first_ns=min((s.first_ns for s in streams if s.first_ns), default=None),
        last_ns=max((s.last_ns for s in streams if s.last_ns), default=None),
        problems=problems + _episode_problems(manifest),
    )
    write_atomic(derived_dir / INDEX_JSON, index.model_dump_json(indent=2).encode())
    return index


def _scan_segment(path: Path, by_topic: dict[str, _StreamScan], problems: list[str]):
    scan = ScanResult()
    messages = 0
    try:
        for msg in iter_records(path, scan):
            messages += 1
            channel = scan.channels.get(msg.channel_id)
            if channel is not None and channel.topic in by_topic:
                by_topic[channel.topic].times.append(msg.log_time)
    except ValueError as exc:  # SegmentError: not an MCAP file at all
        scan.error = str(exc)
    if scan.error or not scan.complete:
        problems.append(f"{path.name}: {scan.error or 'no footer'}")
    _take_thumbnails(path, by_topic)
    return SegmentIndex(
        file=path.name,
        messages=messages,
        chunks=scan.chunks,
        complete=scan.complete,
        error=scan.error,
    )


def _take_thumbnails(path: Path, by_topic: dict[str, _StreamScan]) -> None:
    wanted = {t for t, s in by_topic.items() if s.thumb is None and s.times}
    if not wanted:
        return
    try:
        for frame in read_images(path):
            if frame.topic in wanted:
                by_topic[frame.topic].thumb = frame.jpeg
                wanted.discard(frame.topic)
                if not wanted:
                    return
    except ValueError:
        return


def _stream_index(info, scan: _StreamScan, thumbs: Path) -> StreamIndex:
    times = np.sort(np.asarray(scan.times, dtype=np.int64))
    out = StreamIndex(
        name=info.name,
        topic=info.topic,
        frames=len(times),
        fps_nominal=info.fps,
        drops_reported=info.drops,
    )
    if len(times) == 0:
        return out
    out.first_ns, out.last_ns = int(times[0]), int(times[-1])
    if len(times) > 1:
        span_s = (times[-1] - times[0]) / 1e9
        out.fps_measured = (len(times) - 1) / span_s if span_s > 0 else None
        period = 1.0 / info.fps
        dt = np.diff(times) / 1e9
        out.gaps_detected = int(np.sum(np.maximum(np.round(dt / period) - 1, 0)[dt > 1.5 * period]))
        out.rate = _rate(times)
    if scan.thumb is not None:
        out.thumbnail = _write_thumbnail(scan.thumb, thumbs / f"{info.name}.jpg")
    return out


def _rate(times: np.ndarray) -> list[tuple[float, float]]:
    """Frames per second in one-second bins from the first frame."""
    t = (times - times[0]) / 1e9
    counts = np.bincount(t.astype(np.int64))
    return [(float(i), float(c)) for i, c in enumerate(counts)]


def _write_thumbnail(jpeg: bytes, out: Path) -> str | None:
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        return None
    h, w = img.shape[:2]
    small = cv2.resize(img, (THUMB_WIDTH, max(1, round(h * THUMB_WIDTH / w))))
    rgb = np.ascontiguousarray(small[:, :, ::-1])
    write_atomic(out, simplejpeg.encode_jpeg(rgb, quality=80, colorspace="RGB"))
    return out.name


def _episode_problems(manifest: SessionManifest) -> list[str]:
    return [f"episode {e.index} never stopped" for e in manifest.episodes if e.stop_ns is None]


def run_job(ctx) -> str:
    """Job entry point (`ingest`): index the session, mark it verified or invalid."""
    from server.sessions import after_ingest

    index = index_session(
        ctx.root.raw_dir(ctx.session_id), ctx.root.derived_dir(ctx.session_id), ctx.progress
    )
    after_ingest(ctx.catalog, ctx.session_id, index)
    frames = ", ".join(f"{s.name} {s.frames}" for s in index.streams)
    log.info("session %s indexed: %s", ctx.session_id, frames)
    if index.problems:
        return "problems: " + "; ".join(index.problems)
    return f"verified: {frames} frames"
