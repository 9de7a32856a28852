"""The GoPro's exposure from the blends it filmed, when no telemetry or tag gives it.

A frame exposed over [s, s + e] while the marker changed at c shows the fraction
a = clip((s + e - c) / e, 0, 1) of the new marker. Measured against the pure frames either
side (a least-squares projection of the thumbnail), a blend says c = s + e (1 - a); a pure
old frame says c >= s + e, a pure new one c <= s. So each change's bracket is
`[s_lo + e w_lo, s_hi + e w_hi]`, linear in the unknown exposure e, and the exposure that
lets the most brackets agree with the sync camera's (the max-margin linear program over
offset, drift and e) is the estimate. Without blends, e and the offset cannot be told apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

from server.pipeline.sync_detect import NO_ID, FrameIds
from server.pipeline.sync_fit import MAX_GAP_S, Changes, Matches

PURE = 0.1  # a blend fraction within this of 0 or 1 counts as a pure frame
FRACTION_SD = 0.05  # error of a measured blend fraction (noise, compression): widens brackets


@dataclass(frozen=True)
class BlendChanges:
    """GoPro changes whose bracket is [s_lo + e w_lo, s_hi + e w_hi] for exposure e (s)."""

    s_lo: np.ndarray
    w_lo: np.ndarray
    s_hi: np.ndarray
    w_hi: np.ndarray
    old: np.ndarray
    new: np.ndarray
    blended: int  # changes with at least one frame that is neither pure

    def at(self, exposure_s: float) -> Changes:
        """The brackets for `exposure_s`, each side widened by the fraction's error."""
        lo = self.s_lo + exposure_s * (self.w_lo - FRACTION_SD)
        hi = self.s_hi + exposure_s * (self.w_hi + FRACTION_SD)
        return Changes(lo, hi, self.old, self.new)


def _fraction(thumbs: np.ndarray, j: int, old: np.ndarray, d: np.ndarray) -> float:
    dd = float(np.dot(d, d))
    if dd <= 0:
        return 0.5
    return float(np.clip(np.dot(thumbs[j].ravel().astype(np.float32) - old, d) / dd, 0, 1))


def blend_changes(frames: FrameIds) -> BlendChanges:
    """Exposure-linear brackets of every id change (the changes `extract_changes` takes)."""
    if frames.thumbs is None:
        raise ValueError("blend brackets need the frames' thumbnails")
    ids, t, th = frames.ids, frames.times, frames.thumbs
    seen = np.flatnonzero(ids != NO_ID)
    rows = []
    for p, q in zip(seen[:-1], seen[1:], strict=True):
        if ids[p] == ids[q] or t[q] - t[p] > MAX_GAP_S:
            continue
        if any(j not in th for j in range(p, q + 1)) if isinstance(th, dict) else False:
            continue  # a frame between them was not decoded
        ref_o = p - 1 if p > 0 and ids[p - 1] == ids[p] else p
        ref_n = q + 1 if q + 1 < len(ids) and ids[q + 1] == ids[q] else q
        old = th[ref_o].ravel().astype(np.float32)
        d = th[ref_n].ravel().astype(np.float32) - old
        a = {j: _fraction(th, j, old, d) for j in range(p, q + 1)}
        lo = [j for j in a if a[j] < 1 - PURE]
        hi = [j for j in a if a[j] > PURE]
        j_lo, j_hi = (max(lo) if lo else p), (min(hi) if hi else q)
        w_lo = 1 - a[j_lo] if lo else 0.5
        w_hi = 1 - a[j_hi] if hi else 0.5
        blended = any(PURE <= x <= 1 - PURE for x in a.values())
        rows.append((t[j_lo], w_lo, t[j_hi], w_hi, ids[p], ids[q], blended))
    if not rows:
        empty = np.zeros(0)
        return BlendChanges(empty, empty, empty, empty, empty.astype(int), empty.astype(int), 0)
    s_lo, w_lo, s_hi, w_hi, old, new, bl = map(np.asarray, zip(*rows, strict=True))
    return BlendChanges(s_lo.astype(float), w_lo, s_hi.astype(float), w_hi, old, new, int(bl.sum()))


OUTLIER_MS = 0.5  # a match the least-violation exposure violates by more is left out


def estimate_exposure(
    pi: Changes, ip: np.ndarray, gp: BlendChanges, ig: np.ndarray, max_s: float
) -> float:
    """Exposure (s) maximising the smallest slack of every matched pair's overlap, after
    leaving out the matches that the least-L1-violation (offset, drift, exposure) violates.

    Variables (ms): offset o, drift u (ppm, about the GoPro brackets' centre), exposure e in
    [0, max_s]. A GoPro time b maps to o + b + u 1e-6 (b - centre); the scale's effect on
    e (< 1e-3 of it) is ignored.
    """
    a_lo, a_hi = pi.lo[ip] * 1e3, pi.hi[ip] * 1e3
    b_lo, b_hi = gp.s_lo[ig] * 1e3, gp.s_hi[ig] * 1e3
    w_lo, w_hi = gp.w_lo[ig] - FRACTION_SD, gp.w_hi[ig] + FRACTION_SD
    centre = float(np.mean(b_lo))
    k_lo, k_hi = (b_lo - centre) * 1e-6, (b_hi - centre) * 1e-6
    n = len(ip)
    ones = np.ones(n)
    # mapped GoPro lo <= Pi hi ; Pi lo <= mapped GoPro hi
    a_ub = np.concatenate([np.stack([ones, k_lo, w_lo], 1), np.stack([-ones, -k_hi, -w_hi], 1)])
    b_ub = np.concatenate([a_hi - b_lo, b_hi - a_lo])
    bounds = [(None, None), (-1000, 1000), (0, max_s * 1e3)]
    slack = np.concatenate([-np.eye(n), -np.eye(n)])
    x = _solve(np.r_[0, 0, 0, np.ones(n)], np.hstack([a_ub, slack]), b_ub,
               bounds + [(0, None)] * n)  # fmt: skip
    keep = np.tile(x[3:] <= OUTLIER_MS, 2)
    a_ub, b_ub = a_ub[keep], b_ub[keep]
    x = _solve([0, 0, 0, -1], np.hstack([a_ub, np.ones((len(a_ub), 1))]), b_ub,
               bounds + [(None, None)])  # fmt: skip
    return float(x[2]) * 1e-3


def _solve(c, a_ub, b_ub, bounds) -> np.ndarray:
    res = linprog(c, A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs")
    if res.status != 0:
        raise ValueError(f"exposure estimate failed: {res.message}")
    return res.x


def matched(pi: Changes, gp: Changes, m: Matches) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (pi change, gopro change) of the matches `m` (found by their brackets)."""
    ip = np.array([int(np.flatnonzero((pi.lo == a) & (pi.hi == b))[0]) for a, b in
                   zip(m.a_lo, m.a_hi, strict=True)])  # fmt: skip
    ig = np.array([int(np.flatnonzero((gp.lo == a) & (gp.hi == b))[0]) for a, b in
                   zip(m.b_lo, m.b_hi, strict=True)])  # fmt: skip
    return ip, ig
