"""A camera's constant offset from the frames it took of a marker sequence with known draw
times (docs/contract.md, "Latency calibration"). numpy only: it runs on the Pi.

A frame exposed over [s, s + e] while the screen changed from marker a to marker b at c
shows the fraction alpha = (s + e - c) / e of b. Its mid-exposure is then
c + e (alpha - 1/2), while the manifest's model puts it at t + M (t the frame's timestamp,
M = `StreamInfo.mid_exposure_offset_ns` without latency). The camera's offset is what the
model is late by:

    L = t + M - c - e (alpha - 1/2)

one reading per blended frame; with the exposure known, L is their mean; without it, L and
e come out of the linear least squares over blends of different alpha. Readings more than
4 robust sd off the rest are dropped (a misread blend), and frames that show a marker
purely must not contradict the fit (their window lies inside that marker's display
interval): those are counted as a check.

alpha is measured against the camera's own pure images of both markers (per-pixel medians
of the frames that show each), separately over the pixels that turn brighter and those
that turn darker, and averaged. A camera's response curve bends those two the opposite
way, so it is measured from them: the exponent gamma of light = (code / 255) ** gamma at
which they agree best over all blends (1 for a linear camera, about 2.2 for sRGB-like
encoding); the blends are then read in light.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PURE = 0.04  # alpha within this of 0 or 1: a pure frame, not a blend
MIN_CONTRAST = 40.0  # code values two markers' pure images must differ by at a pixel used
MIN_TEMPLATE_FRAMES = 3  # frames that show a marker, for its pure image
MIN_CHANGES = 10
MIN_BLENDS = 6
GAMMA_BLENDS = 40  # blends the response curve is measured from, at most
MIN_ALPHA_SPREAD = 0.15  # sd of alpha needed to tell the exposure from the offset
OUTLIER_SD = 4.0
BRACKET_TOLERANCE_NS = 1_000_000
MAX_BRACKET_VIOLATIONS = 0.2


class CalibrationError(ValueError):
    """The frames cannot give a trustworthy offset; the message is one line."""


@dataclass(frozen=True)
class Observations:
    """One camera's frames as the fit sees them (in frame order).

    `times_ns`: timestamps; `mid_offset_ns`: the manifest model's timestamp to mid-exposure
    (latency left out); `exposure_ns`: each frame's exposure, 0 when unknown; `ids`: the
    sync marker detected, -1 none; `images`: grayscale, all the same size."""

    times_ns: np.ndarray
    mid_offset_ns: np.ndarray
    exposure_ns: np.ndarray
    ids: np.ndarray
    images: np.ndarray


@dataclass(frozen=True)
class OffsetFit:
    offset_ns: float  # what the model's mid-exposure is late by (display lag included)
    sd_ns: float  # the estimate's standard error
    exposure_ns: float | None  # the fitted exposure (None: too few distinct blends)
    exposure_known: bool
    changes: int  # marker changes seen
    blends: int  # blended frames used
    dropped: int  # blended frames dropped as outliers
    bracket_violations: int  # pure frames that contradict the fit by > 1 ms
    brackets: int
    gamma: float = 1.0  # the camera's response: light = (code / 255) ** gamma


def _fractions(
    image: np.ndarray, old: np.ndarray, new: np.ndarray, gamma: float = 1.0
) -> tuple[float, float] | None:
    """The fraction of `new` in `image` over the pixels that brighten and those that darken
    (pure images `old`, `new`; code values taken to light as (v / 255) ** gamma)."""
    d = new - old
    up, down = d > MIN_CONTRAST, d < -MIN_CONTRAST
    if up.sum() < 20 or down.sum() < 20:
        return None
    parts = [_side_fraction(image[m] / 255, old[m] / 255, new[m] / 255, gamma) for m in (up, down)]
    return parts[0], parts[1]


def blend_fraction(
    image: np.ndarray, old: np.ndarray, new: np.ndarray, gamma: float = 1.0
) -> float | None:
    """The fraction of `new` in `image` (pure images `old`, `new`); None: too little contrast."""
    parts = _fractions(image, old, new, gamma)
    return None if parts is None else float(np.clip(np.mean(parts), 0.0, 1.0))


def _side_fraction(x: np.ndarray, o: np.ndarray, n: np.ndarray, gamma: float) -> float:
    """The fraction of `n` in `x` in light, all three in [0, 1] code values."""
    lo, dn = np.clip(o, 0, 1) ** gamma, np.clip(n, 0, 1) ** gamma - np.clip(o, 0, 1) ** gamma
    return float(np.dot(np.clip(x, 0, 1) ** gamma - lo, dn) / max(float(np.dot(dn, dn)), 1e-12))


def response_gamma(blends: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> float:
    """The exponent taking the camera's code values to light, (v / 255) ** gamma: where the
    brightening and darkening pixels of the same blends agree best (a grid, then a finer one
    around its best). 1 when too few blends say."""
    if len(blends) < MIN_BLENDS:
        return 1.0
    sides = []  # per blend and side: code values (image, old, new) of its changing pixels
    for image, old, new in blends[:: max(1, len(blends) // GAMMA_BLENDS)]:
        d = new - old
        masks = (d > MIN_CONTRAST, d < -MIN_CONTRAST)
        sides.append([(image[m] / 255, old[m] / 255, new[m] / 255) for m in masks])

    def disagreement(gamma: float) -> float:
        total = 0.0
        for pair in sides:
            up, down = (_side_fraction(*side, gamma) for side in pair)
            total += (up - down) ** 2
        return total

    grid = np.geomspace(0.4, 3.0, 21)
    best = grid[int(np.argmin([disagreement(g) for g in grid]))]
    fine = best * np.geomspace(0.9, 1.1, 11)
    return float(fine[int(np.argmin([disagreement(g) for g in fine]))])


def fit_offset(
    obs: Observations,
    change_ns: np.ndarray,
    change_ids: np.ndarray,
    name: str = "camera",
    sweep_ns: float = 0.0,
) -> OffsetFit:
    """Fit the offset from frames of a screen that showed `change_ids[i]` from
    `change_ns[i]` (session clock, ids distinct). Raises `CalibrationError` with the reason.

    `sweep_ns`: how long a change takes to cross the marker (a screen's scan-out from its
    top row to its bottom one, plus the camera's rolling-shutter readout). The marker's
    fraction is then the mean over that sweep, linear in the exposure's start only while
    the whole sweep lies inside the exposure: blends nearer 0 or 1 than sweep / 2e are
    left out (that constant delay to the sweep's middle cancels against the sync camera)."""
    n = len(obs.ids)
    seen = np.flatnonzero(obs.ids >= 0)
    if len(seen) == 0:
        raise CalibrationError(
            f"{name}: saw no marker in {n} frames (point it at the screen; a tactile camera "
            "with its finger opened)"
        )
    where = {int(i): k for k, i in enumerate(change_ids.tolist())}
    transitions = []  # (first frame, last frame, change index)
    for p, q in zip(seen[:-1], seen[1:], strict=True):
        a, b = int(obs.ids[p]), int(obs.ids[q])
        k = where.get(b)
        if a != b and k is not None and k > 0 and int(change_ids[k - 1]) == a:
            transitions.append((p, q, k))
    if len(transitions) < MIN_CHANGES:
        raise CalibrationError(
            f"{name}: saw {len(transitions)} marker changes, needs {MIN_CHANGES} (is the whole "
            "marker in view, sharp and lit?)"
        )
    images = obs.images.astype(np.float32)
    pure: dict[int, np.ndarray] = {}
    for marker in {int(change_ids[k]) for _, _, k in transitions} | {
        int(change_ids[k - 1]) for _, _, k in transitions
    }:
        frames = np.flatnonzero(obs.ids == marker)
        if len(frames) >= MIN_TEMPLATE_FRAMES:
            pure[marker] = np.median(images[frames], axis=0)

    candidates = [  # (frame, change, old marker's pure image, new marker's)
        (j, k, pure[int(change_ids[k - 1])], pure[int(change_ids[k])])
        for p, q, k in transitions
        if int(change_ids[k - 1]) in pure and int(change_ids[k]) in pure
        for j in range(p, q + 1)
    ]
    rough = [(images[j], a, b) for j, _, a, b in candidates]
    gamma = response_gamma(
        [blend for blend in rough if 0.1 < (blend_fraction(*blend) or 0.0) < 0.9]
    )
    readings = []  # (y = t + M - c, alpha, exposure)
    brackets = []  # (y, +1: pure new, window after c; -1: pure old, window before c, e)
    for j, k, old, new in candidates:
        alpha = blend_fraction(images[j], old, new, gamma)
        if alpha is None:
            continue
        y = float(obs.times_ns[j] + obs.mid_offset_ns[j] - change_ns[k])
        e = float(obs.exposure_ns[j])
        if PURE < alpha < 1 - PURE:
            readings.append((y, alpha, e))
        elif e > 0:
            brackets.append((y, 1.0 if alpha >= 1 - PURE else -1.0, e))
    if len(readings) < MIN_BLENDS:
        raise CalibrationError(
            f"{name}: {len(readings)} frames caught a change inside their exposure, needs "
            f"{MIN_BLENDS} (exposure too short, or its frames locked to the screen's refresh: "
            "film longer or at another frame rate)"
        )
    r = np.asarray(readings)
    y, alpha, e = r[:, 0], r[:, 1], r[:, 2]
    known = bool(np.all(e > 0))
    keep = np.ones(len(y), bool)
    for _ in range(5):
        est = _solve(y[keep], alpha[keep], e[keep], known, name)
        resid = y - est[0] - (e if known else est[1]) * (alpha - 0.5)
        spread = 1.4826 * np.median(np.abs(resid[keep] - np.median(resid[keep])))
        new_keep = np.abs(resid) <= max(OUTLIER_SD * spread, 50_000.0)
        if np.array_equal(new_keep, keep) or new_keep.sum() < MIN_BLENDS:
            break
        keep = new_keep
    if sweep_ns > 0:  # the blends whose exposure holds the whole sweep
        e_est = e if known else np.full(len(e), est[1])
        margin = np.where(e_est > 0, sweep_ns / (2 * np.maximum(e_est, 1.0)), 1.0)
        keep &= (alpha > PURE + margin) & (alpha < 1 - PURE - margin)
        if keep.sum() < MIN_BLENDS:
            raise CalibrationError(
                f"{name}: {keep.sum()} blends with the screen's whole sweep "
                f"({sweep_ns / 1e6:.1f} ms) inside the exposure, needs {MIN_BLENDS} (a "
                "longer exposure, a smaller marker, or film longer)"
            )
    est, sd = _solve(y[keep], alpha[keep], e[keep], known, name, with_sd=True)
    offset = float(est[0])
    fitted_e = float(est[1]) if not known else _exposure_seen(y[keep], alpha[keep])
    violations = 0
    for yb, side, eb in brackets:
        mid = yb - offset  # the frame's mid-exposure relative to the change
        gap = mid - eb / 2 if side > 0 else -(mid + eb / 2)  # must be >= 0
        violations += gap < -BRACKET_TOLERANCE_NS
    if brackets and violations > MAX_BRACKET_VIOLATIONS * len(brackets):
        raise CalibrationError(
            f"{name}: {violations} of {len(brackets)} pure frames contradict the fit (a wrong "
            "exposure_us or timestamp mark in the config?)"
        )
    return OffsetFit(
        offset_ns=offset,
        sd_ns=sd,
        exposure_ns=fitted_e,
        exposure_known=known,
        changes=len(transitions),
        blends=int(keep.sum()),
        dropped=int((~keep).sum()),
        bracket_violations=int(violations),
        brackets=len(brackets),
        gamma=gamma,
    )


def _solve(y, alpha, e, known: bool, name: str, with_sd: bool = False):
    """(offset[, exposure]) from `y = L + e (alpha - 1/2)`; with `with_sd` also L's sd."""
    if known:
        x = y - e * (alpha - 0.5)
        est = np.array([x.mean()])
        if not with_sd:
            return est
        return est, float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("inf")
    if np.std(alpha) < MIN_ALPHA_SPREAD:
        raise CalibrationError(
            f"{name}: its exposure is not in the config and its blends are too alike to tell "
            "it from the offset (set exposure_us, or film longer)"
        )
    a = np.column_stack([np.ones_like(alpha), alpha - 0.5])
    est, *_ = np.linalg.lstsq(a, y, rcond=None)
    if not with_sd:
        return est
    resid = y - a @ est
    dof = max(len(y) - 2, 1)
    cov = np.linalg.inv(a.T @ a) * float(resid @ resid) / dof
    return est, float(np.sqrt(cov[0, 0]))


def _exposure_seen(y: np.ndarray, alpha: np.ndarray) -> float | None:
    """The exposure the blends show on their own (a check of the configured one)."""
    if len(y) < 3 or np.std(alpha) < MIN_ALPHA_SPREAD:
        return None
    a = np.column_stack([np.ones_like(alpha), alpha - 0.5])
    est, *_ = np.linalg.lstsq(a, y, rcond=None)
    return float(est[1])
