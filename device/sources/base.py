"""The camera source interface: every kind of camera yields `Frame`s in the session clock."""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Frame:
    """One captured image: JPEG bytes, driver capture time (session-clock ns), driver sequence."""

    jpeg: bytes
    t_ns: int
    seq: int
    exposure_us: int | None = None


class SourceError(RuntimeError):
    """A camera cannot be used as configured (wrong format, missing library)."""


class SourceGone(SourceError):
    """The camera disappeared (unplugged, driver error); it may come back."""


class Source(ABC):
    """A camera. `open()` then iterate `frames()`; `close()` may be called from any thread.

    `frames()` raises `SourceGone` when the camera disappears; the recorder then calls
    `close()`, waits and tries `open()` again. A finite source (replay) just ends.
    Sequence numbers restart with each `open()`.
    """

    name: str

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def frames(self) -> Iterator[Frame]: ...

    @abstractmethod
    def close(self) -> None: ...

    def set_frame_rate(self, fps: float) -> bool:
        """Run at `fps` after the frame now due (before `open()`: from the start); thread safe.
        The recorder detunes the sync camera outside episodes, where the sync phases are.
        False: this source cannot change its rate while streaming (it keeps its own)."""
        return False


def boottime_minus_monotonic_ns() -> int:
    """CLOCK_BOOTTIME - CLOCK_MONOTONIC (time spent suspended; 0 on a Pi that never sleeps)."""
    m0 = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
    b = time.clock_gettime_ns(time.CLOCK_BOOTTIME)
    m1 = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
    return b - (m0 + m1) // 2
