"""The sync-marker sequence (docs/contract.md, "Sync markers").

One `DICT_4X4_1000` marker (ids 100-999) at a time, each shown for a random dwell
(default uniform 80-160 ms), ids never repeating within a minute. The `/sync` page, the
`sync-video` renderer and the synthetic sync camera all draw from `MarkerSchedule`, so a
synthetic session and its synthetic GoPro clip show the same changes.

Beside the marker the screen shows a timing field (`FIELD_BOX`: white during the one
refresh in which the marker changes, black otherwise) and a reference ramp (`RAMP_X`,
`RAMP_LEVELS`: cells of ordered dither at known fractions of white, so a camera's response
curve can be read from the same frame). `render_screen` draws that layout; the page's
`sync.js` draws the same one.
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


# The screen's layout in marker modules: the marker's black square spans [0, 6] x [0, 6],
# its white quiet zone [-1, 7]; the screen is SCREEN_MODULES wide and high, from SCREEN_ORIGIN.
FIELD_BOX = (-3.0, -0.75, -1.5, 6.75)  # x0, y0, x1, y1: the timing field (all but the edges)
RAMP_X = (7.5, 9.0)  # the ramp's column; its cells split [0, 6] evenly, top to bottom
RAMP_LEVELS = (0.0, 0.25, 0.5, 0.75, 1.0)  # fraction of white (linear light) of each cell
SCREEN_ORIGIN = (-3.5, -1.0)
SCREEN_MODULES = (13, 8)
BAYER4 = np.array([[0, 8, 2, 10], [12, 4, 14, 6], [3, 11, 1, 9], [15, 7, 13, 5]])


def ramp_cells() -> list[tuple[float, float, float, float]]:
    """(x0, y0, x1, y1) of each ramp cell, in marker modules, top to bottom."""
    n = len(RAMP_LEVELS)
    return [(RAMP_X[0], 6 * k / n, RAMP_X[1], 6 * (k + 1) / n) for k in range(n)]


def dither(level: float, shape: tuple[int, int]) -> np.ndarray:
    """A 0/255 ordered-dither (4x4 Bayer) pattern whose mean is `level` of white."""
    h, w = shape
    tiles = np.tile(BAYER4, (h // 4 + 1, w // 4 + 1))[:h, :w]
    return np.where(tiles < round(level * 16), 255, 0).astype(np.uint8)


def render_screen(
    marker_id: int | None, pulse: bool, module_px: int, field: bool = True
) -> np.ndarray:
    """The whole sync screen (grayscale, SCREEN_MODULES modules of `module_px`): white, the
    marker (none: blank), the timing field (white when `pulse`) and the ramp (without
    `field`: neither, the page before the timing field)."""
    m = module_px
    w, h = SCREEN_MODULES[0] * m, SCREEN_MODULES[1] * m
    out = np.full((h, w), 255, np.uint8)

    def box(x0: float, y0: float, x1: float, y1: float) -> tuple[slice, slice]:
        ox, oy = SCREEN_ORIGIN
        return (slice(round((y0 - oy) * m), round((y1 - oy) * m)),
                slice(round((x0 - ox) * m), round((x1 - ox) * m)))  # fmt: skip

    if marker_id is not None:
        ys, xs = box(-1, -1, 7, 7)
        out[ys, xs] = render_marker(marker_id, 8 * m)
    if not field:
        return out
    ys, xs = box(*FIELD_BOX)
    out[ys, xs] = 255 if pulse else 0
    for level, cell in zip(RAMP_LEVELS, ramp_cells(), strict=True):
        ys, xs = box(*cell)
        out[ys, xs] = dither(level, (ys.stop - ys.start, xs.stop - xs.start))
    return out


def screen_image(marker_id: int | None, pulse: bool, size: tuple[int, int]) -> np.ndarray:
    """`render_screen` as large as fits, centred on a white (width, height) image, as the page
    draws it."""
    w, h = size
    m = max(1, min(h // SCREEN_MODULES[1], w // SCREEN_MODULES[0]))
    screen = render_screen(marker_id, pulse, m)
    out = np.full((h, w), 255, np.uint8)
    y0, x0 = (h - screen.shape[0]) // 2, (w - screen.shape[1]) // 2
    out[y0 : y0 + screen.shape[0], x0 : x0 + screen.shape[1]] = screen
    return out


class ShowsState:
    """What a screen with `marker_at`, `changes_between` and `pulse_ns` shows, field included."""

    pulse_ns: int

    def marker_at(self, t_ns: int) -> int | None:  # pragma: no cover (the subclass's)
        raise NotImplementedError

    def changes_between(self, t0_ns: int, t1_ns: int) -> list[tuple[int, int]]:  # pragma: no cover
        raise NotImplementedError

    def state_at(self, t_ns: int) -> tuple[int | None, bool]:
        """(marker id, timing field white) on screen at `t_ns`."""
        marker = self.marker_at(t_ns)
        return marker, marker is not None and bool(
            self.changes_between(t_ns - self.pulse_ns + 1, t_ns + 1)
        )

    def state_changes_between(self, t0_ns: int, t1_ns: int) -> list[int]:
        """Times in [t0, t1) at which what the screen shows changes (markers and field)."""
        out = {t for t, _ in self.changes_between(t0_ns, t1_ns)}
        out |= {t + self.pulse_ns for t, _ in self.changes_between(t0_ns - self.pulse_ns, t1_ns)}
        return sorted(t for t in out if t0_ns <= t < t1_ns)


@dataclass(frozen=True)
class SyncScreen(ShowsState):
    """What a sync screen shows over session time: schedules played from given start times.

    Used by synthetic sources and the synthetic GoPro clip so both film the same screen.
    """

    windows: tuple[tuple[int, MarkerSchedule], ...]  # (session-clock start ns, schedule)
    pulse_ns: int = 16_666_667  # the timing field stays white one 60 Hz refresh per change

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
