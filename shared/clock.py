"""The session clock (docs/contract.md, "Clock").

Session time = CLOCK_MONOTONIC + (realtime - monotonic sampled once at session start):
it reads like wall time but never jumps when NTP steps the realtime clock.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from datetime import UTC, datetime


@dataclass(frozen=True)
class SessionClock:
    realtime_minus_monotonic_ns: int

    @classmethod
    def start(cls) -> SessionClock:
        # Sample the pair back to back; take the middle monotonic reading to halve the error.
        m0 = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
        r = time.clock_gettime_ns(time.CLOCK_REALTIME)
        m1 = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
        return cls(r - (m0 + m1) // 2)

    def from_monotonic_ns(self, monotonic_ns: int) -> int:
        """A driver timestamp on CLOCK_MONOTONIC (V4L2, libcamera) in session time."""
        return monotonic_ns + self.realtime_minus_monotonic_ns

    def now_ns(self) -> int:
        return self.from_monotonic_ns(time.clock_gettime_ns(time.CLOCK_MONOTONIC))


def datetime_from_ns(ns: int) -> datetime:
    """Session-clock nanoseconds as an aware UTC datetime (microsecond precision)."""
    return datetime.fromtimestamp(ns / 1e9, tz=UTC)


def ns_from_datetime(dt: datetime) -> int:
    return int(round(dt.timestamp() * 1e6)) * 1000
