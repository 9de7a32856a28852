"""Pipeline stage `sync`: the GoPro-to-session clock mapping, written to `derived/sync.json`.

session time (ns) = offset_ns + scale * gopro_video_seconds * 1e9 (docs/contract.md,
"Processing outputs"). With sync phases at the start and the end of a
session the scale (drift) is estimated; with one phase it is 1 and `drift_known` is false.
See `sync_fit` for how the marker changes constrain the mapping, `sync_exposure` for
the brackets measured from blended frames (and the GoPro's exposure when unknown) and
`sync_field` for the ramp beside the marker that linearises those blends. The sync
camera's times are first moved to the start of its middle row's exposure from what the
manifest says they mark (docs/contract.md, "Frame timestamps"); the GoPro's video time is
mapped to the start of its middle row's exposure (a rolling shutter's readout, measured
from the blends, is in `CameraSummary.readout_s`). A display that updates its rows over a
while (its scan-out, which the sync camera measures) is modelled in both cameras' rows,
every change then timed where the canvas's middle row shows it (docs/benchmarks.md,
"Alignment").
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
from pydantic import BaseModel, Field

from server.pipeline import sync_exposure, sync_field, sync_fit
from server.pipeline.derived import SYNC_JSON, derived_dir, save_model
from server.pipeline.imu import gopro_shutter_s
from server.pipeline.stage import Stage, StageContext, StageRefused
from server.pipeline.sync_detect import NO_ID, FrameIds, detect_gopro, detect_sync_camera
from server.pipeline.sync_fit import Changes, FitError, Matches
from server.pipeline.video import (
    Chapter,
    VideoError,
    probe_chapters,
    session_gopro_files,
    tagged_shutter_s,
)
from shared.manifest import SessionManifest, StreamInfo, read_manifest
from shared.mcapio import session_segments
from shared.topics import SYNC_IMAGE

MIN_MATCHES = 20  # matched changes needed at all
MIN_PHASE_MATCHES = 10  # matched changes for a stretch to count as a sync phase
MIN_DRIFT_SPAN_S = 10.0  # phases closer than this do not pin the drift
PHASE_GAP_S = 5.0  # matched changes further apart than this belong to different phases
JITTER_TOL_S = 0.001  # timestamp jitter allowed beyond each bracket
MAX_REJECTED_FRACTION = 0.1
PLAUSIBLE_DRIFT_PPM = 100.0  # GoPro clocks: users report ~40 ppm
BAD_INTERVAL_S = 0.002  # a frame interval this far from a whole number of periods is bad
MAX_BAD_INTERVALS = 0.2
MAX_UNCERTAINTY_MS = 8.0  # posterior sd of the aligned time beyond which the fit is refused
# a feasible region narrower than this means the brackets contradict one another: the
# footage's timing is not what the aligner models (docs/benchmarks.md, "Alignment")
MIN_FEASIBLE_WIDTH_MS = 0.05
SCANOUT_MODEL_S = 0.001  # a display scan-out longer than this is modelled (`RowTiming.sigma`)
MIN_BLENDS = 5  # blended GoPro changes needed to estimate its exposure
GOPRO_LOCK_FRACTION = 0.05  # fewer blended changes than this: the GoPro locks to the display
PHASE_WARN_Z = 3.0  # a phase this many sds off the mapping gets a warning
PHASE_REFUSE_Z = 6.0  # ...and this many, and PHASE_REFUSE_MS, refuses the fit
PHASE_REFUSE_MS = 5.0
PHASE_SD_FLOOR_MS = 0.25  # the per-phase sd is never taken smaller (grid, bracket noise)
# A GoPro's rolling-shutter readout when its blends cannot tell it (docs/benchmarks.md,
# "Alignment"): published figures for GoPro 60 fps modes run from ~8 to ~17 ms (HERO3+
# 1080p60 14.8 ms, Deshaker's table; HERO4 Black 2.7K 59.94 16.9 ms, a Gyroflow lens
# profile), taken as uniform over [8, 17] ms: mean and sd
READOUT_PRIOR_S = 0.0125
READOUT_PRIOR_SD_S = 0.0026


class SyncError(ValueError):
    """No trustworthy mapping: no usable sync phase, or residuals that do not hold up."""


class SyncWindow(BaseModel):
    start_ns: int
    stop_ns: int
    gopro_start_s: float
    gopro_stop_s: float
    n_matches: int


class PhaseOffset(BaseModel):
    """One sync phase fitted on its own (scale 1), against the whole session's mapping."""

    gopro_t_s: float = Field(description="GoPro video time at the phase's centre")
    n_matches: int
    offset_ms: float = Field(
        description="the phase's own session-minus-GoPro offset minus the mapping's there"
    )
    sd_ms: float = Field(description="posterior sd of the phase's own offset")


class SyncResidual(BaseModel):
    t_s: float = Field(description="GoPro video time of the matched change")
    residual_ms: float = Field(description="Pi bracket centre minus mapped GoPro bracket centre")
    half_width_ms: float = Field(description="half the sum of both brackets' widths")
    inlier: bool


class CameraSummary(BaseModel):
    frames: int
    frames_with_marker: int
    changes: int
    exposure_s: float
    exposure_source: str
    field_changes: int = Field(
        default=0, description="changes bracketed with the timing field beside the marker too"
    )
    readout_s: float | None = Field(
        default=None,
        description="rolling-shutter readout (top row to bottom row) its blends were read "
        "with, row band by row band; 0: none seen (a global shutter, or no blends to tell); "
        "None: not modelled (the sync camera: its times are moved to its middle row)",
    )
    readout_source: str = Field(default="", description="where readout_s comes from")


class SyncFit(BaseModel):
    """The mapping and how far to trust it: what the report, the page and `process --json`
    show. `sync.json` holds a `SyncResult`, which adds the evidence."""

    scale: float
    offset_ns: int
    drift_ppm: float
    drift_known: bool
    n_matches: int
    residual_rms_ms: float
    residual_max_ms: float
    feasible_width_ms: float = Field(
        description="widest spread of session times the feasible (offset, scale) region gives "
        "any GoPro frame: a bound on the alignment error when the brackets hold"
    )
    uncertainty_ms: float = Field(
        description="posterior standard deviation of the aligned time, largest over the video"
    )
    drift_unknown_error_ms: float | None = Field(
        default=None,
        description="with one sync phase: the error an undetected drift of PLAUSIBLE_DRIFT_PPM "
        "adds at the GoPro frame furthest from the phase (None when the drift is estimated)",
    )
    windows: list[SyncWindow] = Field(description="the sync phases the fit used")

    @classmethod
    def of(cls, result: SyncFit) -> SyncFit:
        """The fit part of a `SyncResult`."""
        return cls.model_validate(result.model_dump(include=set(cls.model_fields)))


class SyncResult(SyncFit):
    format: str = "vitamin.sync/1"
    n_seen_both: int = Field(description="sync-camera changes with a same-ids GoPro change")
    n_rejected: int = Field(description="of those, how many contradict the mapping")
    margin_ms: float = Field(
        description="largest possible smallest margin inside every bracket (< 0: jitter)"
    )
    warnings: list[str] = Field(default_factory=list)
    phases: list[PhaseOffset] = Field(
        default_factory=list, description="each sync phase's own offset, against the mapping"
    )
    phase_spread_ms: float = Field(
        default=0.0, description="largest minus smallest of the phases' offset_ms"
    )
    residuals: list[SyncResidual]
    display_scanout_s: float | None = Field(
        default=None,
        description="how long the display took to update its rows, the canvas's top to its "
        "bottom, from the sync camera's blends over its rows (None: no slope seen); above "
        "SCANOUT_MODEL_S both cameras' rows are read with it",
    )
    sync_camera: CameraSummary
    gopro: CameraSummary
    gopro_files: list[str]

    def session_ns(self, gopro_s: np.ndarray | float) -> np.ndarray | float:
        """Session time (ns, float) of GoPro video time `gopro_s`."""
        return self.offset_ns + self.scale * np.asarray(gopro_s) * 1e9

    def gopro_s(self, session_ns: np.ndarray | float) -> np.ndarray | float:
        return (np.asarray(session_ns, np.float64) - self.offset_ns) / (self.scale * 1e9)


Exposure = tuple[float, float, str]  # shortest and longest possible exposure (s), source


def sync_stream(manifest: SessionManifest) -> StreamInfo:
    stream = next((s for s in manifest.streams if s.topic == SYNC_IMAGE), None)
    if stream is None:
        raise SyncError(f"the manifest lists no sync camera stream ({SYNC_IMAGE})")
    return stream


def sync_exposure_s(manifest: SessionManifest) -> Exposure:
    """The sync camera's exposure from the manifest, else anything up to its frame period."""
    stream = sync_stream(manifest)
    if stream.exposure_us:
        e = stream.exposure_us * 1e-6
        return e, e, "manifest exposure_us"
    return 0.0, 1.0 / stream.fps, "unknown: up to the frame period"


def gopro_exposure_s(chapters: list[Chapter]) -> Exposure:
    shutter = gopro_shutter_s(chapters[0].path)
    if shutter is not None:
        return shutter, shutter, "GPMF shutter"
    shutter = tagged_shutter_s(chapters[0].path)
    if shutter is not None:
        return shutter, shutter, "comment tag shutter_s"
    return 0.0, 1.0 / chapters[0].fps, "unknown: up to the frame period"


def _summary(
    frames: FrameIds,
    changes: Changes,
    exposure: Exposure,
    field_changes: int,
    readout: tuple[float, str] | None = None,
) -> CameraSummary:
    return CameraSummary(
        frames=len(frames.ids),
        frames_with_marker=frames.detected,
        changes=len(changes),
        exposure_s=exposure[1],
        exposure_source=exposure[2],
        field_changes=field_changes,
        readout_s=None if readout is None else readout[0],
        readout_source="" if readout is None else readout[1],
    )


def run_sync(
    session_dir: Path,
    use_field: bool = False,
    rolling: bool = True,
    field_bands: bool = True,
    scanout: bool = True,
) -> SyncResult:
    """Detect, match and fit; write `derived/sync.json`. Raises SyncError to refuse
    (`use_field`, `rolling`, `field_bands`, `scanout`: as `align`'s)."""
    raw = Path(session_dir) / "raw"
    manifest = read_manifest(raw)
    pi_exposure = sync_exposure_s(manifest)
    paths = session_gopro_files(raw)
    if not paths:
        raise SyncError("no GoPro video under raw/gopro: nothing to align")
    chapters = probe_chapters(paths)
    gp_exposure = gopro_exposure_s(chapters)
    work = derived_dir(session_dir)  # the thumbnails spill here (unlinked files)
    work.mkdir(parents=True, exist_ok=True)
    pi_frames = detect_sync_camera(raw, SYNC_IMAGE, spill_dir=work)
    if len(pi_frames.ids) == 0:
        raise SyncError(f"no sync camera frames ({SYNC_IMAGE}) in the session")
    # the aligner's frame time is the start of the exposure of the frame's middle row
    stream = sync_stream(manifest)
    shift_ns = stream.mid_exposure_offset_ns() - (stream.exposure_us or 0) * 500
    pi_frames = replace(pi_frames, times=pi_frames.times + shift_ns)
    gp_frames = detect_gopro(chapters, spill_dir=work)
    end_s = chapters[-1].start_s + chapters[-1].duration_s
    result = align(
        pi_frames, gp_frames, pi_exposure, gp_exposure, end_s, use_field, rolling, field_bands,
        scanout, pi_readout_s=(stream.readout_us or 0) * 1e-6,
    )  # fmt: skip
    result.gopro_files = [p.name for p in paths]
    save_model(work / SYNC_JSON, result)
    return result


def read_sync(session_dir: Path) -> SyncResult:
    path = derived_dir(session_dir) / SYNC_JSON
    return SyncResult.model_validate_json(path.read_bytes())


def align(
    pi_frames: FrameIds,
    gp_frames: FrameIds,
    pi_exposure: Exposure,
    gp_exposure: Exposure,
    video_end_s: float | None = None,
    use_field: bool = False,
    rolling: bool = True,
    field_bands: bool = True,
    scanout: bool = True,
    pi_readout_s: float = 0.0,
) -> SyncResult:
    """The mapping from per-frame ids of both cameras (pure; raises SyncError).

    `video_end_s`: where the GoPro video ends (default: its last frame given), for the
    uncertainty at the far end. The frames' ramp (beside the marker) linearises their
    blends; `use_field` also takes the timing field's rows (measured, not kept: see
    docs/benchmarks.md, "Alignment"). With `rolling`, a GoPro whose blends change with the
    row (a rolling shutter) is read band by band at the readout they show, the timing
    field's rows among the bands unless `field_bands` is False; without `rolling`, as a
    global shutter (the aligner before it, kept measurable). A display that updates its
    rows over a while (its scan-out, which the sync camera measures) is modelled in both
    cameras' bands unless `scanout` is False. `pi_readout_s`: the sync camera's own
    rolling-shutter readout, for telling the display's scan-out from it.
    """
    pi_frames = distrust_bad_timestamps(pi_frames)
    ref_ns = int(pi_frames.times[0])
    pi_s = (pi_frames.times - ref_ns).astype(np.float64) * 1e-9
    pi = sync_fit.extract_changes(pi_s, pi_frames.ids, pi_exposure[:2])
    pi_field, scanout_s, modelled_s = 0, None, None  # the scan-out seen, and modelled
    if pi_frames.thumbs is not None and pi_exposure[0] == pi_exposure[1] > 0:
        frames = replace(pi_frames, times=pi_s)
        readings = _readings(frames, use_field)
        pi_timing = display_timing(frames, readings, pi_exposure[0], pi_readout_s)
        scanout_s = None if pi_timing is None else pi_timing.sigma * pi_exposure[0]
        if scanout and scanout_s is not None and abs(scanout_s) >= SCANOUT_MODEL_S:
            modelled_s = scanout_s
        else:
            pi_timing = None  # the display changes all at once, as the global model has it
        blends = sync_exposure.blend_changes(
            frames, readings, exposure_max_s=pi_exposure[1], timing=pi_timing
        )
        pi, pi_field = blends.at(pi_exposure[0]), blends.field_changes
    gp = sync_fit.extract_changes(gp_frames.times, gp_frames.ids, gp_exposure[:2])
    _require_phase(pi_frames, gp_frames, pi, gp)
    gp_readout, gp_blended, gp_field, timing = None, None, 0, None
    if gp_frames.thumbs is not None:
        if gp_exposure[0] != gp_exposure[1]:  # no longer than a frame (the clip may have gaps)
            period = _period_s(gp_frames, gp_exposure[1])
            gp_exposure = (0.0, min(gp_exposure[1], period), gp_exposure[2])
        readings = _readings(gp_frames, use_field)
        readings = readings if field_bands else readings.without_bands()
        ratio = sync_exposure.readout_ratio(gp_frames, readings) if rolling else None
        timing = None if ratio is None else sync_exposure.RowTiming(ratio[0])
        if rolling and modelled_s is not None:
            got = _scanned_brackets(pi, gp_frames, readings, timing, gp_exposure, modelled_s)
        else:
            got = _gopro_brackets(pi, gp_frames, readings, timing, gp_exposure)
        gp, gp_exposure, timing, blends = got
        gp_blended, gp_field = blends.blended, blends.field_changes
        gp_readout = _readout(timing, ratio, gp_exposure[0]) if rolling else (0.0, "not looked for")
    matches, n_seen = _robust_matches(pi, gp)
    estimate_scale = _spans_drift(matches)
    try:
        fit = sync_fit.fit_intervals(matches, estimate_scale, JITTER_TOL_S)
    except FitError as exc:
        raise SyncError(f"the sync fit failed: {exc}") from exc
    _check_rejections(n_seen - int(fit.inliers.sum()), n_seen)
    t_end = video_end_s if video_end_s is not None else float(gp_frames.times[-1])
    sd_ms = max(fit.posterior.sd_s(t) for t in (0.0, t_end)) * 1e3
    if sd_ms > MAX_UNCERTAINTY_MS:
        raise SyncError(
            "the sync fit is not trustworthy: the matched changes leave the aligned time "
            f"uncertain by {sd_ms:.1f} ms (limit {MAX_UNCERTAINTY_MS} ms); record a longer "
            "sync phase"
        )
    width = max(sync_fit.region_extent(matches, fit, estimate_scale, t) for t in (0.0, t_end))
    inliers = matches.take(fit.inliers)
    phases = phase_offsets(inliers, fit.mapping)
    warnings = (
        refresh_lock_warnings(pi_frames)
        + gopro_lock_warnings(gp_blended, len(gp))
        + phase_disagreement(phases)
        + unfitted_phase_warnings(len(phase_groups(inliers.a_mid)), len(phases))
        + contradiction_warnings(width * 1e3)
        + scanout_warnings(scanout_s, timing)
    )
    return _result(
        ref_ns,
        matches,
        fit,
        estimate_scale,
        feasible_width_ms=width * 1e3,
        uncertainty_ms=sd_ms,
        n_seen_both=n_seen,
        warnings=warnings,
        display_scanout_s=scanout_s,
        phases=phases,
        phase_spread_ms=phase_spread_ms(phases),
        drift_unknown_error_ms=None if estimate_scale else _drift_unknown_ms(matches, t_end),
        sync_camera=_summary(pi_frames, pi, pi_exposure, pi_field),
        gopro=_summary(gp_frames, gp, gp_exposure, gp_field, gp_readout),
    )


GoproBrackets = tuple[Changes, Exposure, sync_exposure.RowTiming | None, sync_exposure.BlendChanges]


def _gopro_brackets(
    pi: Changes,
    frames: FrameIds,
    readings: sync_field.FieldReadings,
    timing: sync_exposure.RowTiming | None,
    exposure: Exposure,
) -> GoproBrackets:
    """The GoPro's brackets (`_blend_brackets`) with its rows read as `timing` says (None:
    all at once), and its exposure; with a rolling shutter the readout prior as e = R / rho."""
    blends = sync_exposure.blend_changes(frames, readings, exposure[1], timing=timing)
    prior = None
    if timing is not None:
        rho = abs(timing.rho)
        prior = (min(READOUT_PRIOR_S / rho, exposure[1]), READOUT_PRIOR_SD_S / rho)
    gp, exposure = _blend_brackets(pi, blends, exposure, prior)
    return gp, exposure, timing, blends


SCAN_ITERATIONS = 4  # exposure, then the bands read at it, until the exposure holds to 1 %


def _scanned_brackets(
    pi: Changes,
    frames: FrameIds,
    readings: sync_field.FieldReadings,
    plain: sync_exposure.RowTiming | None,
    exposure: Exposure,
    scanout_s: float,
) -> GoproBrackets:
    """`_gopro_brackets` on a display that scans out over `scanout_s` (the sync camera's
    measure): the GoPro's bands read with the scan-out's term beside the readout's. A known
    exposure fixes that term; an unknown one is found along the bands' `ScanValley`: its
    chi^2 with the readout prior gives a first e and its sd, the blends against the sync
    camera's brackets a better one, the bands are read again at it, until it holds."""
    order = plain.sign if plain else sync_exposure.slope_order(frames, readings)
    if not order:
        return _gopro_brackets(pi, frames, readings, plain, exposure)
    period = _period_s(frames, exposure[1])
    if exposure[0] == exposure[1] > 0:
        timing = sync_exposure.timing_at(frames, readings, order, scanout_s, exposure[0], period)
        return _gopro_brackets(pi, frames, readings, timing or plain, exposure)
    valley = sync_exposure.scan_valley(frames, readings, order, scanout_s, period)
    if valley is None:  # the bands do not show the scan-out: as without it
        return _gopro_brackets(pi, frames, readings, plain, exposure)
    prior = valley.exposure((READOUT_PRIOR_S, READOUT_PRIOR_SD_S))
    e = prior[0]
    for _ in range(SCAN_ITERATIONS):
        blends = sync_exposure.blend_changes(frames, readings, exposure[1], timing=valley.at(e))
        gp, got = _blend_brackets(pi, blends, exposure, prior)
        held, e = abs(got[0] - e) <= 0.01 * e, got[0]
        if held:
            break
    else:
        blends = sync_exposure.blend_changes(frames, readings, exposure[1], timing=valley.at(e))
        gp = blends.at(e)
    source = f"{got[2]}, on the display's {scanout_s * 1e3:.1f} ms scan-out"
    return gp, (e, e, source), valley.at(e), blends


def _period_s(frames: FrameIds, longest_s: float) -> float:
    """The frames' period (their median interval; `longest_s` with too few frames)."""
    if len(frames.times) < 3:
        return longest_s
    return float(np.median(np.diff(frames.times)))


def _readout(
    timing: sync_exposure.RowTiming | None, ratio: tuple[float, int] | None, exposure_s: float
) -> tuple[float, str]:
    """The GoPro's readout for its summary: rho times its exposure, or none seen."""
    if timing is None:
        return 0.0, "none seen: no blend fraction that changes with the row"
    if timing.sigma:
        how = "from the blends' slopes over the rows and the screen's height, the display's "
        how += "scan-out apart"
    else:
        how = f"from the row slope of the blends in {ratio[1] if ratio else 0} frames"
    return timing.rho * exposure_s, f"estimated: {timing.rho:.2f} exposures, {how}"


def _readings(frames: FrameIds, use_field: bool) -> sync_field.FieldReadings:
    readings = sync_field.read_field(frames.thumbs, frames.corners)
    return readings if use_field else readings.without_fractions()


def _blend_brackets(
    pi: Changes,
    blends: sync_exposure.BlendChanges,
    exposure: Exposure,
    prior: tuple[float, float] | None = None,
) -> tuple[Changes, Exposure]:
    """The GoPro's changes bracketed by its blends (see `sync_exposure`), at its exposure,
    or, when that is unknown, at the exposure the blends say. With a rolling shutter the
    readout prior (READOUT_PRIOR_S, as an exposure `prior`: mean, sd) joins the blends'
    fit: it decides where the blends alone cannot (a GoPro locked to the display)."""
    if exposure[0] == exposure[1]:
        return blends.at(exposure[0]), exposure
    longest_s = exposure[1]
    if blends.blended < MIN_BLENDS and prior is None:
        e = longest_s / 2  # the exposure cannot be told from the offset: take the middle
        return blends.at(e), (e, e, f"unknown: {blends.blended} blended changes, half a frame")
    with_prior = "" if prior is None else " and the readout prior"
    if blends.blended < MIN_BLENDS:
        e = prior[0]
        return blends.at(e), (e, e, f"from the readout prior ({blends.blended} blended changes)")
    guess = blends.at(longest_s / 2 if prior is None else prior[0])
    matches, _ = _robust_matches(pi, guess)
    try:
        first = sync_fit.fit_intervals(matches, _spans_drift(matches), JITTER_TOL_S)
        ip, ig = sync_exposure.matched(pi, guess, matches.take(first.inliers))
        # with the prior the fit is never degenerate: every matched bracket takes part,
        # weighted by its width
        narrow = sync_exposure.NARROW_S if prior is None else np.inf
        e = sync_exposure.fit_exposure(pi, ip, blends, ig, longest_s, prior, narrow)
        if e is None and prior is not None:
            e, with_prior = prior[0], " (too few: from the readout prior)"
        if e is None:
            e = sync_exposure.estimate_exposure(pi, ip, blends, ig, longest_s, longest_s / 2)
    except (FitError, ValueError) as exc:
        raise SyncError(f"the GoPro's exposure could not be estimated: {exc}") from exc
    return blends.at(e), (e, e, f"estimated from {blends.blended} blended changes{with_prior}")


def phase_offsets(m: Matches, mapping: sync_fit.Mapping) -> list[PhaseOffset]:
    """Each phase's own offset (scale 1, posterior mean and sd) minus the mapping's there."""
    out = []
    for g in phase_groups(m.a_mid):
        phase = m.take(np.isin(np.arange(len(m)), g))
        try:
            post = sync_fit.posterior_mean(phase, False, JITTER_TOL_S)
        except FitError:
            continue
        centre = float(np.mean(phase.b_mid))
        own = post.mapping(centre) - centre
        out.append(
            PhaseOffset(
                gopro_t_s=centre,
                n_matches=len(g),
                offset_ms=(own - (mapping(centre) - centre)) * 1e3,
                sd_ms=post.sd_s(centre) * 1e3,
            )
        )
    return out


def display_timing(
    frames: FrameIds, readings: sync_field.FieldReadings, exposure_s: float, readout_s: float
) -> sync_exposure.RowTiming | None:
    """How the sync camera's rows see a change (its readout over its exposure, known, and
    the display's scan-out over it, fitted: `sync_exposure.scanout_timing`), or None when its
    blends show no slope over its rows (a global shutter on a display that changes at once).
    The scan-out S (top of the canvas to its bottom) is `sigma * exposure_s`."""
    ratio = sync_exposure.readout_ratio(frames, readings)
    if ratio is None or not frames.corners:
        return None
    order = 1 if ratio[0] > 0 else -1
    return sync_exposure.scanout_timing(frames, readings, order, rho=readout_s / exposure_s)


def scanout_warnings(
    scanout_s: float | None, gopro_timing: sync_exposure.RowTiming | None
) -> list[str]:
    """A warning when the sync camera saw the display update its rows over a while and the
    GoPro's rows were not read with it (too few of its frames show a slope over its rows)."""
    if scanout_s is None or abs(scanout_s) < SCANOUT_MODEL_S:
        return []
    if gopro_timing is not None and gopro_timing.sigma:
        return []
    return [
        f"the display updated its rows over {scanout_s * 1e3:.1f} ms (its scan-out, seen in "
        "the sync camera's blends), but the GoPro's frames did not show it row by row: the "
        "alignment does not model it there and can be off by several ms "
        "(docs/benchmarks.md, Alignment)"
    ]


def contradiction_warnings(feasible_width_ms: float) -> list[str]:
    """A warning when the matched changes' brackets leave (almost) no mapping that meets
    them all: their model does not hold for this footage, and the posterior sd, squeezed
    into that sliver, understates the error (measured: 0.4-9.6 ms off with an sd of 0.00)."""
    if feasible_width_ms >= MIN_FEASIBLE_WIDTH_MS:
        return []
    return [
        f"the matched changes' brackets leave no room for one mapping (feasible width "
        f"{feasible_width_ms:.2f} ms): the cameras' timing is not what the aligner models "
        "(a display's scan-out, a GoPro rate locked 2:1 to the refresh), so uncertainty_ms "
        "understates the error; record the sync phases on another screen or refresh rate"
    ]


def phase_spread_ms(phases: list[PhaseOffset]) -> float:
    """Largest minus smallest of the phases' own offsets (0 without any)."""
    offsets = [p.offset_ms for p in phases]
    return max(offsets) - min(offsets) if offsets else 0.0


def unfitted_phase_warnings(n_phases: int, n_fitted: int) -> list[str]:
    """A warning when some sync phase's matched changes admit no offset of their own."""
    if n_fitted >= n_phases:
        return []
    return [
        f"{n_phases - n_fitted} of {n_phases} sync phases could not be fitted on their own: "
        "their brackets contradict one another, so the phase check could not be made"
    ]


def phase_disagreement(phases: list[PhaseOffset]) -> list[str]:
    """Warnings for phases further off the mapping than their sd allows; raises SyncError
    when one is off by more than PHASE_REFUSE_Z sds and PHASE_REFUSE_MS."""
    out = []
    for p in phases:
        z = abs(p.offset_ms) / max(p.sd_ms, PHASE_SD_FLOOR_MS)
        where = f"the sync phase at {p.gopro_t_s:.1f} s of GoPro video"
        if z > PHASE_REFUSE_Z and abs(p.offset_ms) > PHASE_REFUSE_MS:
            raise SyncError(
                f"phase disagreement: {where} is {p.offset_ms:+.1f} ms off the mapping the "
                f"others give ({z:.0f} sd): the clocks jumped or a phase was misread"
            )
        if z > PHASE_WARN_Z:
            out.append(
                f"phase disagreement: {where} is {p.offset_ms:+.2f} ms off the mapping "
                f"({z:.1f} sd, sd {p.sd_ms:.2f} ms)"
            )
    return out


def gopro_lock_warnings(blended: int | None, n_changes: int) -> list[str]:
    """A warning when hardly any of the GoPro's `n_changes` changes shows a blend
    (`blended`, `BlendChanges.blended`: with a rolling shutter a blend in any band of rows
    counts, the timing field's included; None: no thumbnails to tell): its frames are
    locked to the display's refresh (e.g. 59.94 fps against 59.94 Hz), so every change
    falls at the same phase of its frames and its brackets do not narrow."""
    if blended is None or n_changes == 0:
        return []
    if blended >= max(MIN_BLENDS, GOPRO_LOCK_FRACTION * n_changes):
        return []
    return [
        f"only {blended} of the GoPro's {n_changes} marker changes fell inside an exposure: "
        "its frames are locked to the display's refresh, which can bias the alignment by up "
        "to a quarter of its frame period; show /sync on a display whose refresh is not the "
        "GoPro's frame rate, e.g. a 50 or 75 Hz mode (or change the GoPro's rate)"
    ]


def distrust_bad_timestamps(frames: FrameIds) -> FrameIds:
    """Treat frames whose timestamps break the camera's frame grid as missed detections.

    A frame stamped off its capture time makes both of its intervals differ from a whole
    number of frame periods. Refuses when too many intervals do (timestamps taken when
    software received the frames rather than by the driver).
    """
    d = np.diff(frames.times).astype(np.float64) * 1e-9
    if len(d) < 3:
        return frames
    period = float(np.median(d))
    r = np.abs(d - np.maximum(1, np.round(d / period)) * period) > BAD_INTERVAL_S
    if r.mean() > MAX_BAD_INTERVALS:
        raise SyncError(
            f"the sync camera's timestamps are not capture times: {r.mean():.0%} of its frame "
            f"intervals are more than {BAD_INTERVAL_S * 1e3:g} ms off its {period * 1e3:.2f} ms "
            "period"
        )
    bad = np.zeros(len(frames.ids), bool)
    bad[1:-1] = r[:-1] & r[1:]
    ids = np.where(bad, NO_ID, frames.ids).astype(np.int32)
    return replace(frames, ids=ids)


def refresh_lock_warnings(frames: FrameIds) -> list[str]:
    """A warning when the sync camera's frame period in the sync phases is a multiple of a
    display refresh.

    The page changes markers at the display's refresh; at 30 fps against 60 Hz every change
    falls at the same phase of the camera's frames, so the camera's brackets do not dither
    and a bias of up to a quarter of its frame period can remain that no fit can see.
    """
    # the period in the sync phases (frames showing a marker): the recorder detunes it there
    shown = frames.ids != NO_ID
    both = shown[1:] & shown[:-1]
    d = np.diff(frames.times)[both] if both.sum() > 2 else np.diff(frames.times)
    period = float(np.median(d)) * 1e-9 if len(d) > 1 else 0.0
    out = []
    for hz in (60.0, 59.94, 120.0, 50.0):
        k = period * hz
        if period and round(k) >= 1 and abs(k - round(k)) < 0.02:
            out.append(
                f"the sync camera's frame period ({period * 1e3:.2f} ms) is {round(k)} refreshes "
                f"of a {hz:g} Hz display: changes drawn on refresh do not dither against its "
                "frames, which can bias the alignment by several ms; run it at a rate that "
                "does not divide the refresh (the recorder's default: `phase_fps` 29.5)"
            )
            break
    return out


def _drift_unknown_ms(m: Matches, t_end: float) -> float:
    centre = float(np.mean(m.b_mid))
    return PLAUSIBLE_DRIFT_PPM * 1e-6 * max(centre, t_end - centre) * 1e3


def _require_phase(pi_frames: FrameIds, gp_frames: FrameIds, pi: Changes, gp: Changes) -> None:
    if len(pi) < MIN_MATCHES or len(gp) < MIN_MATCHES:
        raise SyncError(
            "no usable sync phase: marker changes seen by the sync camera "
            f"{len(pi)} ({pi_frames.detected} frames with a marker), by the GoPro {len(gp)} "
            f"({gp_frames.detected} frames with a marker); need at least {MIN_MATCHES} each"
        )


def _robust_matches(pi: Changes, gp: Changes) -> tuple[Matches, int]:
    """Matches on one mapping, and how many sync-camera changes had any candidate."""
    ip, ig = sync_fit.candidate_matches(pi, gp)
    cand = Matches(pi.lo[ip], pi.hi[ip], gp.lo[ig], gp.hi[ig])
    if len(cand) < MIN_MATCHES:
        raise SyncError(
            f"no usable sync phase: only {len(cand)} marker changes appear in both cameras "
            f"(need {MIN_MATCHES}); did both film the /sync screen at the same time?"
        )
    inl = sync_fit.refine(cand, sync_fit.ransac(cand), _spans_drift(cand))
    resid = cand.a_mid - cand.b_mid  # any consistent choice: only ties between duplicates
    keep = np.zeros(len(cand), bool)
    idx = np.flatnonzero(inl)
    keep[idx[sync_fit.one_to_one(ip[idx], ig[idx], resid[idx] - np.median(resid[idx]))]] = True
    if keep.sum() < MIN_MATCHES:
        raise SyncError(
            f"no usable sync phase: only {int(keep.sum())} marker changes agree on one clock "
            f"mapping (need {MIN_MATCHES})"
        )
    return cand.take(keep), len(np.unique(ip))


def phase_groups(t_s: np.ndarray) -> list[np.ndarray]:
    """Indices of `t_s` grouped into phases separated by more than PHASE_GAP_S."""
    order = np.argsort(t_s)
    cuts = np.flatnonzero(np.diff(t_s[order]) > PHASE_GAP_S) + 1
    return np.split(order, cuts)


def _spans_drift(m: Matches) -> bool:
    groups = [g for g in phase_groups(m.a_mid) if len(g) >= MIN_PHASE_MATCHES]
    if len(groups) < 2:
        return False
    centres = [float(np.mean(m.a_mid[g])) for g in groups]
    return max(centres) - min(centres) >= MIN_DRIFT_SPAN_S


def _check_rejections(rejected: int, n: int) -> None:
    if rejected > max(3, MAX_REJECTED_FRACTION * n):
        raise SyncError(
            f"the sync fit is not trustworthy: {rejected} of {n} marker changes seen by both "
            "cameras contradict the clock mapping the others agree on"
        )


def _result(
    ref_ns: int, m: Matches, fit: sync_fit.IntervalFit, estimate_scale: bool, **fields
) -> SyncResult:
    """The mapping, its windows and residuals, plus the given `fields`."""
    mapping = fit.mapping
    resid_ms = (m.a_mid - mapping(m.b_mid)) * 1e3
    inl = fit.inliers
    windows = []
    for g in phase_groups(m.a_mid[inl]):
        a, b = m.a_mid[inl][g], m.b_mid[inl][g]
        windows.append(
            SyncWindow(
                start_ns=ref_ns + round(float(a.min()) * 1e9),
                stop_ns=ref_ns + round(float(a.max()) * 1e9),
                gopro_start_s=float(b.min()),
                gopro_stop_s=float(b.max()),
                n_matches=len(g),
            )
        )
    residuals = [
        SyncResidual(t_s=float(t), residual_ms=float(r), half_width_ms=float(h), inlier=bool(k))
        for t, r, h, k in zip(m.b_mid, resid_ms, m.half * 1e3, inl, strict=True)
    ]
    return SyncResult(
        scale=mapping.scale,
        offset_ns=ref_ns + round(mapping.offset_s * 1e9),
        drift_ppm=(mapping.scale - 1) * 1e6,
        drift_known=estimate_scale,
        n_matches=int(inl.sum()),
        n_rejected=fields["n_seen_both"] - int(inl.sum()),
        residual_rms_ms=float(np.sqrt(np.mean(resid_ms[inl] ** 2))),
        residual_max_ms=float(np.max(np.abs(resid_ms[inl]))),
        margin_ms=fit.margin_s * 1e3,
        windows=windows,
        residuals=residuals,
        gopro_files=[],
        **fields,
    )


# --- stage declaration -------------------------------------------------------------------


def session_inputs(ctx: StageContext) -> list[Path]:
    """The Pi's manifest and segments and the GoPro chapters (a stage that reads both)."""
    try:
        ctx.manifest  # noqa: B018 (a session that cannot be read is refused here)
    except (OSError, ValueError) as exc:
        raise StageRefused(f"cannot read session {ctx.session_dir.name}: {exc}") from exc
    ctx.chapters  # noqa: B018 (refuses without a readable GoPro video)
    return [ctx.raw / "session.json", *session_segments(ctx.raw), *ctx.gopro_files]


def _run(ctx: StageContext) -> str:
    ctx.progress(0.0, "detecting markers")
    try:
        r = run_sync(ctx.session_dir)
    except (SyncError, VideoError) as exc:
        raise StageRefused(str(exc)) from exc
    return f"{r.n_matches} matched changes, uncertainty {r.uncertainty_ms:.2f} ms"


STAGE = Stage(
    name="sync",
    version=7,  # 7: display scan-out; 6: the field among the row bands; 5: row bands; 4: ramp
    run=_run,
    inputs=session_inputs,
    outputs=(SYNC_JSON,),
    description="GoPro-to-session clock mapping from the /sync markers both cameras filmed",
)
