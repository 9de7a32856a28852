"""Replay a recorded stream: frames from an MCAP session/segment or a video file.

Timestamps are the recorded ones, shifted (by default) so the first frame falls at
`open()` in the current session clock; `realtime` paces frames as they were recorded.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import simplejpeg

from device.sources.base import Frame, Source, SourceError
from shared import mcapio
from shared.clock import SessionClock

VIDEO_SUFFIXES = {".mp4", ".mov", ".mkv", ".avi", ".webm"}


class ReplaySource(Source):
    def __init__(
        self,
        name: str,
        path: Path,
        clock: SessionClock,
        *,
        topic: str | None = None,
        size: tuple[int, int] | None = None,  # video only: resize to (width, height)
        realtime: bool = True,
        retime: bool = True,
        max_frames: int | None = None,
    ) -> None:
        self.name = name
        self.path = Path(path)
        self.clock = clock
        self.topic = topic
        self.size = size
        self.realtime = realtime
        self.retime = retime
        self.max_frames = max_frames
        self._closed = threading.Event()

    def open(self) -> None:
        if not self.path.exists():
            raise SourceError(f"{self.name}: replay file {self.path} does not exist")
        self._closed.clear()

    def close(self) -> None:
        self._closed.set()

    def frames(self) -> Iterator[Frame]:
        recorded = self._video() if self.path.suffix.lower() in VIDEO_SUFFIXES else self._mcap()
        start_mono = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
        first: int | None = None
        for seq, (jpeg, t_rec) in enumerate(recorded):
            if self._closed.is_set() or (self.max_frames is not None and seq >= self.max_frames):
                return
            first = t_rec if first is None else first
            due_mono = start_mono + (t_rec - first)
            if self.realtime:
                delay = due_mono - time.clock_gettime_ns(time.CLOCK_MONOTONIC)
                if delay > 0 and self._closed.wait(delay / 1e9):
                    return
            t_ns = self.clock.from_monotonic_ns(due_mono) if self.retime else t_rec
            yield Frame(jpeg, t_ns, seq)

    def _mcap(self) -> Iterator[tuple[bytes, int]]:
        segments = mcapio.session_segments(self.path) if self.path.is_dir() else [self.path]
        if not segments:
            raise SourceError(f"{self.name}: no MCAP segments in {self.path}")
        for segment in segments:
            for image in mcapio.read_images(segment, self.topic):
                yield image.jpeg, image.log_time_ns

    def _video(self) -> Iterator[tuple[bytes, int]]:
        import av  # only replay of video files needs PyAV

        with av.open(str(self.path)) as container:
            stream = container.streams.video[0]
            for frame in container.decode(stream):
                if frame.time is None:
                    continue
                if self.size is not None:
                    frame = frame.reformat(width=self.size[0], height=self.size[1])
                rgb = np.ascontiguousarray(frame.to_ndarray(format="rgb24"))
                yield simplejpeg.encode_jpeg(rgb, quality=85), int(round(frame.time * 1e9))
