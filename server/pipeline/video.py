"""GoPro video of a session: chapters played back to back, decoded with PyAV.

Video time (seconds) runs across chapters: a chapter starts where the previous one ended
(its stream duration), which is how a GoPro splits one recording. Frames come as the
luma plane (grayscale), which is all the marker detectors need and costs no conversion.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from server.gopro import group_recordings


class VideoError(ValueError):
    """A GoPro file cannot be read as video."""


@dataclass(frozen=True)
class Chapter:
    path: Path
    start_s: float  # video time of this chapter's first frame
    duration_s: float
    frames: int
    fps: float
    width: int
    height: int


@dataclass(frozen=True)
class GrayFrame:
    time_s: float  # video time across chapters
    gray: np.ndarray


def session_gopro_files(raw_dir: Path) -> list[Path]:
    """The GoPro chapters under `raw/gopro/` of the first (or only) recording, in order."""
    gopro_dir = Path(raw_dir) / "gopro"
    files = (
        [p for p in gopro_dir.glob("*") if p.suffix.lower() == ".mp4"] if gopro_dir.is_dir() else []
    )
    groups = group_recordings(files)
    if len(groups) > 1:
        names = ", ".join(g[0].name for g in groups)
        raise VideoError(f"raw/gopro holds {len(groups)} recordings ({names}); expected one")
    return groups[0] if groups else []


def probe_chapters(paths: list[Path]) -> list[Chapter]:
    """Duration, frame count and size of each chapter, with its start in video time."""
    chapters, start = [], 0.0
    for path in paths:
        try:
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                fps = float(stream.average_rate or stream.guessed_rate or 0)
                frames = stream.frames or _count_frames(container, stream)
                if stream.duration is not None and stream.time_base is not None:
                    duration = float(stream.duration * stream.time_base)
                else:
                    duration = frames / fps
                chapters.append(
                    Chapter(
                        path,
                        start,
                        duration,
                        frames,
                        fps,
                        stream.codec_context.width,
                        stream.codec_context.height,
                    )  # fmt: skip
                )
        except (av.error.FFmpegError, IndexError) as exc:
            raise VideoError(f"{path.name}: not a readable video ({exc})") from exc
        start += duration
    return chapters


SHUTTER_TAG = "shutter_s="


def tagged_shutter_s(path: Path) -> float | None:
    """Shutter time from a `shutter_s=<seconds>` word in the file's comment tag, if any.

    For files without GPMF telemetry that know their exposure (the synthetic generator
    writes it; so can a tool that re-encodes GoPro footage).
    """
    try:
        with av.open(str(path)) as container:
            comment = container.metadata.get("comment", "")
    except av.error.FFmpegError:
        return None
    for word in comment.split():
        if word.startswith(SHUTTER_TAG):
            try:
                value = float(word.removeprefix(SHUTTER_TAG))
            except ValueError:
                return None
            return value if 0 < value < 1 else None
    return None


def _count_frames(container, stream) -> int:
    n = sum(1 for p in container.demux(stream) if p.size)
    container.seek(0)
    return n


def luma(frame: av.VideoFrame) -> np.ndarray:
    """The Y plane of a decoded frame as a (height, width) uint8 array (a view, no copy)."""
    if frame.format.name not in ("yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "gray", "nv12"):
        return frame.to_ndarray(format="gray")
    plane = frame.planes[0]
    buf = np.frombuffer(plane, np.uint8).reshape(frame.height, plane.line_size)
    return buf[:, : frame.width]


def iter_gray_frames(
    chapters: list[Chapter],
    *,
    keyframes_only: bool = False,
    spans: list[tuple[float, float]] | None = None,
    size: tuple[int, int] | None = None,
) -> Iterator[GrayFrame]:
    """Frames of the chapters in order, as luma with their video time.

    `keyframes_only` decodes only the keyframes (a fast scan); `spans` (sorted
    (start, stop) video times) decodes only the frames in them, seeking to each; `size`
    (width, height) scales each frame in libswscale (area averaging: the image of
    OpenCV's INTER_AREA within 0.1 grey level, 0.8 ms for a 2.7K frame against 11 ms).
    """
    last = -np.inf
    for chapter in chapters:
        end = chapter.start_s + chapter.duration_s
        local = None
        if spans is not None:
            local = [(a, b) for a, b in spans if b >= chapter.start_s and a <= end]
            if not local:
                continue
        for frame in _decode(chapter, keyframes_only, local, size):
            if frame.time_s > last:  # spans whose seeks overlap give no frame twice
                last = frame.time_s
                yield frame


def _decode(
    chapter: Chapter,
    keyframes_only: bool,
    spans: list[tuple[float, float]] | None,
    size: tuple[int, int] | None = None,
) -> Iterator[GrayFrame]:
    with av.open(str(chapter.path)) as container:
        stream = container.streams.video[0]
        stream.codec_context.thread_type = "AUTO"
        if keyframes_only:
            stream.codec_context.skip_frame = "NONKEY"
        tb = stream.time_base or Fraction(1, 1)
        first_pts = stream.start_time or 0

        def timed(frames) -> Iterator[GrayFrame]:
            for frame in frames:
                t = float((frame.pts - first_pts) * tb) if frame.pts is not None else 0.0
                if size is not None and (frame.width, frame.height) != tuple(size):
                    frame = frame.reformat(width=size[0], height=size[1], interpolation="AREA")
                yield GrayFrame(chapter.start_s + t, luma(frame))

        if spans is None:
            yield from timed(container.decode(stream))
            return
        for a, b in spans:
            target = max(0.0, a - chapter.start_s)
            container.seek(first_pts + int(target / tb), stream=stream, backward=True)
            for frame in timed(container.decode(stream)):
                if frame.time_s > b:
                    break
                if frame.time_s >= a:
                    yield frame


def frame_times(chapters: list[Chapter]) -> np.ndarray:
    """Video time of every frame across chapters, from the packets' timestamps (no decode)."""
    out = []
    for chapter in chapters:
        with av.open(str(chapter.path)) as container:
            stream = container.streams.video[0]
            tb = stream.time_base or Fraction(1, 1)
            first = stream.start_time or 0
            pts = sorted(p.pts for p in container.demux(stream) if p.pts is not None and p.size)
            out.append(chapter.start_s + (np.asarray(pts, np.float64) - first) * float(tb))
    return np.concatenate(out) if out else np.zeros(0)
