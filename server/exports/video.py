"""MP4 pieces written by the workers and joined into a dataset's video files.

Each piece is H.264 (yuv420p, a keyframe every `GOP` frames, no B-frames) with frame k at
pts k / fps; joining remuxes the pieces' packets one after the other (no re-encoding),
shifting their timestamps, so a file's frame j lies at exactly j / fps.
"""

from __future__ import annotations

from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from server.exports.errors import ExportError

CODEC = "libx264"
GOP = 2  # LeRobot's default: random access at every other frame
# one thread: the workers are the parallelism
OPTIONS = {"preset": "veryfast", "crf": "23", "bf": "0", "g": str(GOP), "keyint_min": "1",
           "threads": "1"}  # fmt: skip


def write_piece(images: Iterable[np.ndarray], path: Path, size: tuple[int, int], fps: int) -> str:
    """Encode RGB frames of `size` (width, height) into `path`; returns the path."""
    container = av.open(str(path), mode="w", format="mp4")
    stream = container.add_stream(CODEC, rate=fps)
    cc = stream.codec_context
    cc.width, cc.height = size
    cc.pix_fmt = "yuv420p"
    cc.time_base = Fraction(1, fps)
    cc.options = dict(OPTIONS)
    for k, img in enumerate(images):
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
        frame.pts = k
        frame.time_base = Fraction(1, fps)
        container.mux(stream.encode(frame))
    container.mux(stream.encode(None))
    container.close()
    return str(path)


class VideoJoiner:
    """Appends pieces to one MP4 file; `frames` is how many it holds so far."""

    def __init__(self, path: Path, fps: int) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.fps, self.frames = path, fps, 0
        self.container = av.open(str(path), mode="w", format="mp4")
        self.stream = None

    def append(self, piece: Path, count: int) -> None:
        with av.open(str(piece)) as src:
            ins = src.streams.video[0]
            if self.stream is None:
                self.stream = self.container.add_stream_from_template(ins)
            tb = ins.time_base
            shift = round(Fraction(self.frames, self.fps) / tb)
            n = 0
            for packet in src.demux(ins):
                if packet.size == 0:
                    continue
                packet.pts += shift
                packet.dts += shift
                packet.stream = self.stream
                self.container.mux(packet)
                n += 1
        if n != count:
            raise ExportError(f"{piece.name}: {n} frames encoded, {count} expected")
        self.frames += count
        piece.unlink()

    def close(self) -> None:
        self.container.close()
