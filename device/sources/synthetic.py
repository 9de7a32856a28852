"""Synthetic cameras for tests, the demo and benchmarks.

Patterns: `moving` (a textured scene sliding sideways), `sync` (the sync screen of a
`SyncScreen` in front of a gray room: a frame whose exposure window straddles a marker
change is the exposure-weighted blend of both markers) and `preencoded` (a cycle of
ready-made ~30 KB JPEGs, so a benchmark measures the recorder and not the encoder).

Timing mimics a V4L2 camera: frame k is captured at open + k * period on
CLOCK_MONOTONIC (plus optional jitter); a reader more than `buffers` frames late loses
frames, which shows as a sequence gap. Each frame's exposure starts at its true capture
time, the instant its timestamp names (the aligner's convention, see the README); jitter
and `latency_ns` (a constant lag, what `vitamin-device calibrate-latency` measures) move
the timestamp, not the exposure.
A `Plug` simulates pulling the USB cable.
"""

from __future__ import annotations

import functools
import random
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import numpy as np
import simplejpeg

from device.sources.base import Frame, Source, SourceGone
from shared.clock import SessionClock
from shared.sync_markers import SyncScreen, render_marker

Pattern = Literal["moving", "sync", "preencoded"]


class Plug:
    """The synthetic USB cable: while unplugged the source raises `SourceGone`."""

    def __init__(self) -> None:
        self._plugged = threading.Event()
        self._plugged.set()

    @property
    def plugged(self) -> bool:
        return self._plugged.is_set()

    def unplug(self) -> None:
        self._plugged.clear()

    def replug(self) -> None:
        self._plugged.set()


@dataclass(frozen=True)
class SyntheticOptions:
    pattern: Pattern = "moving"
    screen: SyncScreen | None = None  # for "sync": what the screen shows over session time
    realtime: bool = True  # False: as fast as possible (timestamps still one period apart)
    exposure_us: int | None = None  # None: the whole frame period
    noise: float = 0.0  # std of gaussian pixel noise
    jitter_ns: int = 0  # capture times jitter uniformly by +- this much
    latency_ns: int = 0  # timestamps lag the exposure by this much (a camera's constant lag)
    seed: int = 0
    quality: int = 85
    max_frames: int | None = None
    buffers: int = 8  # like the V4L2 source: 267 ms of slack at 30 fps
    plug: Plug | None = None
    marker_px: int = 400
    variants: int = 30  # distinct pre-encoded frames
    preencoded_quality: int = 65  # ~30 KB at 640x480


class SyntheticSource(Source):
    def __init__(
        self,
        name: str,
        width: int,
        height: int,
        fps: float,
        clock: SessionClock,
        options: SyntheticOptions | None = None,
    ) -> None:
        self.name = name
        self.width, self.height, self.fps = width, height, fps
        self.clock = clock
        self.options = options or SyntheticOptions()
        self._period_ns = 1e9 / fps
        self._closed = threading.Event()
        self._rng = np.random.default_rng(self.options.seed)
        self._jitter = random.Random(self.options.seed)
        self._scene = _texture(width, height, self.options.seed)
        self._scene.flags.writeable = False
        self._marker_frames: dict[int, np.ndarray] = {}
        self._encoded: list[bytes] = []
        self._t0 = 0
        self._k0 = 0  # frame index at _t0 (the last rate change)
        self._new_period_ns: float | None = None  # set_frame_rate's, taken at the next frame
        self._rate_lock = threading.Lock()

    def open(self) -> None:
        self._check_plug()
        self._closed.clear()
        if self.options.pattern == "preencoded" and not self._encoded:
            self._encoded = _preencoded(self.width, self.height, self.options)
        self._t0 = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
        self._k0 = 0

    def close(self) -> None:
        self._closed.set()

    def set_frame_rate(self, fps: float) -> bool:
        with self._rate_lock:
            self._new_period_ns = 1e9 / fps
        return True

    def _due(self, k: int) -> int:
        """When frame k is captured; a rate change counts from the frame after the last one."""
        with self._rate_lock:
            new, self._new_period_ns = self._new_period_ns, None
        if new is not None and new != self._period_ns:
            self._t0 += round((k - self._k0) * self._period_ns)
            self._k0, self._period_ns = k, new
        return self._t0 + round((k - self._k0) * self._period_ns)

    def frames(self) -> Iterator[Frame]:
        opts = self.options
        k = 0
        while not self._closed.is_set():
            self._check_plug()
            if opts.max_frames is not None and k >= opts.max_frames:
                return
            due = self._due(k)
            if opts.realtime:
                now = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
                if now < due:
                    self._closed.wait(min((due - now) / 1e9, 0.1))
                    continue
                if now - due > opts.buffers * self._period_ns:
                    k = self._k0 + int((now - self._t0) // self._period_ns)  # dropped these
                    continue
            jitter = self._jitter.randint(-opts.jitter_ns, opts.jitter_ns) if opts.jitter_ns else 0
            captured_ns = self.clock.from_monotonic_ns(due)
            stamp = captured_ns + jitter + opts.latency_ns
            yield Frame(self._render(k, captured_ns), stamp, k, opts.exposure_us)
            k += 1

    def _check_plug(self) -> None:
        if self.options.plug is not None and not self.options.plug.plugged:
            raise SourceGone(f"{self.name}: synthetic camera unplugged")

    # --- rendering --------------------------------------------------------------------

    def _render(self, k: int, t_ns: int) -> bytes:
        pattern = self.options.pattern
        if pattern == "preencoded":
            return self._encoded[k % len(self._encoded)]
        image = self._sync(k, t_ns) if pattern == "sync" else self._moving(k)
        return self._encode(image)

    def _encode(self, image: np.ndarray, quality: int | None = None) -> bytes:
        if self.options.noise > 0:
            noisy = image + self._rng.normal(0.0, self.options.noise, image.shape)
            image = np.clip(noisy, 0, 255).astype(np.uint8)
        gray = image.ndim == 2
        pixels = np.ascontiguousarray(image[..., None] if gray else image)
        return simplejpeg.encode_jpeg(
            pixels, quality=quality or self.options.quality, colorspace="GRAY" if gray else "RGB"
        )

    def _moving(self, k: int) -> np.ndarray:
        shift = (k * 7) % self.width
        return np.roll(self._scene, shift, axis=1)

    def _sync(self, k: int, t_ns: int) -> np.ndarray:
        """The screen as the sensor integrates it over the exposure starting at t_ns."""
        exposure_ns = (self.options.exposure_us or 0) * 1000 or int(self._period_ns)
        a, b = t_ns, t_ns + exposure_ns
        pieces = _exposure_pieces(self.options.screen, a, b)
        if len(pieces) == 1:
            return self._screen_frame(pieces[0][1], k)
        acc = np.zeros((self.height, self.width), np.float32)
        for weight, marker in pieces:
            acc += self._screen_frame(marker, k).astype(np.float32) * (weight / exposure_ns)
        return np.clip(acc + 0.5, 0, 255).astype(np.uint8)

    def _screen_frame(self, marker: int | None, k: int) -> np.ndarray:
        if marker is None:
            return self._moving(k)[..., 1]  # no screen in view: the room
        if marker not in self._marker_frames:
            frame = np.full((self.height, self.width), 90, np.uint8)
            size = min(self.options.marker_px, self.height, self.width)
            y, x = (self.height - size) // 2, (self.width - size) // 2
            frame[y : y + size, x : x + size] = render_marker(marker, size)
            self._marker_frames[marker] = frame
        return self._marker_frames[marker]


_PREENCODED: dict[tuple, list[bytes]] = {}


def _preencoded(width: int, height: int, options: SyntheticOptions) -> list[bytes]:
    """The cycle of ready-made JPEGs, made once per size and options and shared."""
    key = (width, height, options.seed, options.preencoded_quality, options.variants, options.noise)
    if key not in _PREENCODED:
        maker = SyntheticSource("preencoded", width, height, 30, SessionClock(0), options)
        _PREENCODED[key] = [
            maker._encode(maker._moving(k), options.preencoded_quality)
            for k in range(options.variants)
        ]
    return _PREENCODED[key]


def _exposure_pieces(screen: SyncScreen | None, a: int, b: int) -> list[tuple[int, int | None]]:
    """[(duration ns, marker shown)] covering the window [a, b)."""
    if screen is None:
        return [(b - a, None)]
    cuts = {t for t, _ in screen.changes_between(a + 1, b)}
    for start, schedule in screen.windows:
        cuts.update(t for t in (start, start + schedule.end_ns) if a < t < b)
    edges = [a, *sorted(cuts), b]
    return [(t1 - t0, screen.marker_at(t0)) for t0, t1 in zip(edges, edges[1:], strict=False)]


@functools.cache
def _texture(width: int, height: int, seed: int) -> np.ndarray:
    """A colourful scene with edges and texture that compresses like a real image."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    r = 128 + 100 * np.sin(x / 23.0 + seed)
    g = 128 + 100 * np.sin((x + y) / 37.0)
    b = 128 + 100 * np.cos(y / 19.0)
    image = np.stack([r, g, b], axis=-1)
    for _ in range(12):  # blobs with sharp edges
        cx, cy, rad = rng.integers(0, width), rng.integers(0, height), rng.integers(15, 70)
        mask = (x - cx) ** 2 + (y - cy) ** 2 < rad**2
        image[mask] = rng.integers(0, 256, 3)
    image += rng.normal(0, 1, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)
