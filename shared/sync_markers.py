"""The sync-marker sequence (docs/contract.md, "Sync markers").

One `DICT_4X4_1000` marker (ids 100-999) at a time, each shown for a random dwell
(default uniform 80-160 ms), ids never repeating within a minute. The `/sync` page, the
`sync-video` renderer and the synthetic sync camera all draw from `MarkerSchedule`, so a
synthetic session and its synthetic GoPro clip show the same changes.
"""

from __future__ import annotations

import bisect
import random
from dataclasses import dataclass
from functools import cache

import numpy as np

SYNC_DICTIONARY = "DICT_4X4_1000"
FINGER_DICTIONARY = "DICT_4X4_50"
SYNC_ID_MIN, SYNC_ID_MAX = 100, 999
NO_REPEAT_NS = 60 * 1_000_000_000


@dataclass(frozen=True)
class MarkerSchedule:
    """Marker changes: `change_ns[i]` (relative to the schedule's start) shows `ids[i]`."""

    change_ns: tuple[int, ...]
    ids: tuple[int, ...]
    end_ns: int

    @classmethod
    def generate(
        cls,
        duration_s: float,
        seed: int,
        dwell_ms: tuple[float, float] = (80.0, 160.0),
    ) -> MarkerSchedule:
        lo, hi = dwell_ms
        if not 0 < lo <= hi:
            raise ValueError(f"dwell_ms must satisfy 0 < min <= max, got {dwell_ms}")
        rng = random.Random(seed)
        end_ns = int(duration_s * 1e9)
        recent: list[tuple[int, int]] = []  # (shown at, id) in the last minute
        change_ns, ids = [], []
        t = 0
        while t < end_ns:
            while recent and t - recent[0][0] >= NO_REPEAT_NS:
                recent.pop(0)
            used = {i for _, i in recent}
            marker = rng.randint(SYNC_ID_MIN, SYNC_ID_MAX)
            while marker in used or (ids and marker == ids[-1]):
                marker = rng.randint(SYNC_ID_MIN, SYNC_ID_MAX)
            change_ns.append(t)
            ids.append(marker)
            recent.append((t, marker))
            t += int(rng.uniform(lo, hi) * 1e6)
        return cls(tuple(change_ns), tuple(ids), end_ns)

    def marker_at(self, t_ns: int) -> int | None:
        """The id on screen at `t_ns` after the start, or None outside the schedule."""
        if t_ns < 0 or t_ns >= self.end_ns:
            return None
        return self.ids[bisect.bisect_right(self.change_ns, t_ns) - 1]

    def to_json(self) -> dict:
        return {"change_ms": [t / 1e6 for t in self.change_ns], "ids": list(self.ids)}


@cache
def _dictionary(name: str):
    import cv2  # the recorder imports this module only for synthetic sources

    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def render_marker(marker_id: int, size_px: int, dictionary: str = SYNC_DICTIONARY) -> np.ndarray:
    """A grayscale square image: the marker with a white quiet zone of one module around it."""
    import cv2

    # 4x4 bits + 1 black border each side = 6 modules; quiet zone of 1 module each side = 8.
    module = max(1, size_px // 8)
    marker = cv2.aruco.generateImageMarker(_dictionary(dictionary), marker_id, module * 6)
    out = np.full((size_px, size_px), 255, np.uint8)
    off = (size_px - module * 6) // 2
    out[off : off + module * 6, off : off + module * 6] = marker
    return out


@dataclass(frozen=True)
class SyncScreen:
    """What a sync screen shows over session time: schedules played from given start times.

    Used by synthetic sources and the synthetic GoPro clip so both film the same screen.
    """

    windows: tuple[tuple[int, MarkerSchedule], ...]  # (session-clock start ns, schedule)

    def marker_at(self, t_ns: int) -> int | None:
        for start_ns, schedule in self.windows:
            marker = schedule.marker_at(t_ns - start_ns)
            if marker is not None:
                return marker
        return None

    def changes_between(self, t0_ns: int, t1_ns: int) -> list[tuple[int, int]]:
        """(session time, new id) of every change in [t0, t1): for rendering blended exposures."""
        out = []
        for start_ns, schedule in self.windows:
            for c, marker in zip(schedule.change_ns, schedule.ids, strict=True):
                if t0_ns <= start_ns + c < t1_ns:
                    out.append((start_ns + c, marker))
        return sorted(out)
