"""`process_session`: run the processing stages of one session (what `vitamin-server process`
and the job queued after an upload call).

Stages, each skipped when its inputs (size + mtime of each file) are unchanged since it last
ran and its outputs exist (`derived/.stamps.json`):

- `sync`: `derived/sync.json` (refuses, raising ProcessingError, without a usable sync phase)
- `imu`: `derived/gopro_imu.npz` + `.json` (skipped when the video has no GPMF telemetry)
- `episodes`: `derived/episodes.json` + `derived/episodes/episode_NNNN.frames.npz`
- `gripper`: `derived/gripper_width.npz` + `.json` (skipped without a gripper config)
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, TypeAdapter, ValidationError

from server.pipeline import gripper, slam, stamps
from server.pipeline.derived import SLAM_DIR
from server.pipeline.episodes import EPISODES_JSON, FRAMES_DIR, EpisodeRecord, run_episodes
from server.pipeline.imu import IMU_JSON, IMU_NPZ, ImuError, ImuSummary, run_imu
from server.pipeline.stage import StageContext, StageRefused, StageSkipped
from server.pipeline.sync import (
    PLAUSIBLE_DRIFT_PPM,
    SYNC_JSON,
    SyncError,
    SyncResult,
    read_sync,
    run_sync,
)
from server.pipeline.video import VideoError, frame_times, probe_chapters, session_gopro_files
from shared.manifest import read_manifest
from shared.mcapio import session_segments

Progress = Callable[[float, str], None]
# Bump a stage's version when its code changes what it writes.
VERSIONS = {"sync": 2, "imu": 1, "episodes": 1, "gripper": 1, "slam": slam.STAGE.version}


class ProcessingError(RuntimeError):
    """The session cannot be processed; the message is the one-line reason."""


class StageReport(BaseModel):
    name: str
    status: Literal["ran", "unchanged", "skipped"]
    detail: str = ""
    seconds: float = 0.0


class SyncBrief(BaseModel):
    scale: float
    offset_ns: int
    drift_ppm: float
    drift_known: bool
    n_matches: int
    residual_rms_ms: float
    residual_max_ms: float
    feasible_width_ms: float
    uncertainty_ms: float
    drift_unknown_error_ms: float | None
    windows: int


class EpisodeBrief(BaseModel):
    index: int
    valid: bool
    reason: str
    gopro_start_s: float
    gopro_stop_s: float
    gopro_frames: int


class ProcessSummary(BaseModel):
    session_id: str
    stages: list[StageReport]
    sync: SyncBrief
    episodes: list[EpisodeBrief]
    imu: ImuSummary | None
    gripper: gripper.GripperSummary | None


def _brief(s: SyncResult) -> SyncBrief:
    return SyncBrief(
        **s.model_dump(include=set(SyncBrief.model_fields) - {"windows"}), windows=len(s.windows)
    )


class _Runner:
    """Runs stages with stamps; collects reports."""

    def __init__(self, session_dir: Path, progress: Progress | None) -> None:
        self.dir = session_dir
        self.stamps = stamps.load(session_dir)
        self.reports: list[StageReport] = []
        self.progress = progress or (lambda f, m: None)

    def stage(self, name: str, inputs: list[Path], outputs: list[str], fn: Callable[[], str]):
        want = stamps.StageStamp(
            version=VERSIONS[name], inputs=stamps.file_stamps(self.dir, inputs), outputs=outputs
        )
        if stamps.is_current(self.dir, self.stamps, name, want):
            self.reports.append(StageReport(name=name, status="unchanged"))
            return
        self.stamps.stages.pop(name, None)
        stamps.save(self.dir, self.stamps)
        t0 = time.monotonic()
        detail = fn()
        self.stamps.stages[name] = want
        stamps.save(self.dir, self.stamps)
        self.reports.append(
            StageReport(name=name, status="ran", detail=detail, seconds=time.monotonic() - t0)
        )

    def skipped(self, name: str, why: str) -> None:
        self.stamps.stages.pop(name, None)
        stamps.save(self.dir, self.stamps)
        self.reports.append(StageReport(name=name, status="skipped", detail=why))


def process_session(session_dir: Path, progress: Progress | None = None) -> ProcessSummary:
    """Run every stage for `<data root>/sessions/<id>`; raises ProcessingError to refuse."""
    session_dir = Path(session_dir)
    raw = session_dir / "raw"
    if not raw.is_dir():
        raise ProcessingError(f"no raw/ folder in {session_dir}")
    run = _Runner(session_dir, progress)
    try:
        manifest = read_manifest(raw)
        gopro = session_gopro_files(raw)
        chapters = probe_chapters(gopro)
    except (OSError, ValueError, ValidationError) as exc:
        _drop_aligned_outputs(run)
        raise ProcessingError(f"cannot read session {session_dir.name}: {exc}") from exc
    if not chapters:
        _drop_aligned_outputs(run)
        raise ProcessingError("no GoPro video in raw/gopro: nothing to align")
    pi_inputs = [raw / "session.json", *session_segments(raw)]
    run.progress(0.0, "sync: detecting markers")
    try:
        run.stage("sync", pi_inputs + gopro, [SYNC_JSON], lambda: _sync(session_dir))
    except (SyncError, VideoError) as exc:
        _drop_aligned_outputs(run)
        raise ProcessingError(str(exc)) from exc
    sync = read_sync(session_dir)
    run.progress(0.6, "imu: reading GPMF telemetry")
    _imu_stage(run, chapters, gopro)
    run.progress(0.7, "episodes: mapping button events")
    run.stage(
        "episodes",
        pi_inputs + gopro + [session_dir / "derived" / SYNC_JSON],
        [EPISODES_JSON],
        lambda: _episodes(session_dir, manifest, sync, chapters),
    )
    run.progress(0.8, "gripper: finger markers")
    _gripper_stage(run, session_dir, chapters, gopro)
    run.progress(0.85, "slam: camera trajectory")
    _slam_stage(run, session_dir)
    run.progress(1.0, "done")
    return _summary(session_dir, manifest.session_id, run, sync)


def _drop_aligned_outputs(run: _Runner) -> None:
    """Without a mapping, nothing that depends on it may stay behind from an earlier run."""
    derived = run.dir / "derived"
    (derived / SYNC_JSON).unlink(missing_ok=True)
    (derived / EPISODES_JSON).unlink(missing_ok=True)
    shutil.rmtree(derived / FRAMES_DIR, ignore_errors=True)
    run.skipped("sync", "no clock mapping")
    run.skipped("episodes", "no clock mapping")


def _sync(session_dir: Path) -> str:
    r = run_sync(session_dir)
    return f"{r.n_matches} matched changes"


def _imu_stage(run: _Runner, chapters, gopro: list[Path]) -> None:
    derived = run.dir / "derived"
    try:
        run.stage("imu", gopro, [IMU_NPZ, IMU_JSON], lambda: _imu(chapters, derived))
    except ImuError as exc:
        for name in (IMU_NPZ, IMU_JSON):
            (derived / name).unlink(missing_ok=True)
        run.skipped("imu", str(exc))


def _imu(chapters, derived: Path) -> str:
    s = run_imu(chapters, derived)
    return f"{s.samples} samples at {s.rate_hz:.0f} Hz"


def _episodes(session_dir: Path, manifest, sync: SyncResult, chapters) -> str:
    records = run_episodes(session_dir, manifest, sync, chapters, frame_times(chapters))
    return f"{sum(r.valid for r in records)} of {len(records)} valid"


def _gripper_stage(run: _Runner, session_dir: Path, chapters, gopro: list[Path]) -> None:
    """Widths over the episodes' GoPro frames (the only frames a dataset uses)."""
    derived = session_dir / "derived"
    try:
        config = gripper.find_config(session_dir)
        if config is None:
            raise gripper.GripperError(
                "no gripper config (raw/gripper/ or <data root>/config/gripper/)"
            )
        spans = [(e.gopro_start_s, e.gopro_stop_s) for e in _episode_records(derived)]
        if not spans:
            raise gripper.GripperError("no episodes to measure")
        run.stage(
            "gripper",
            gopro + config.files() + [derived / EPISODES_JSON],
            [gripper.WIDTH_NPZ, gripper.WIDTH_JSON],
            lambda: gripper.describe(gripper.run_gripper(chapters, config, derived, spans)),
        )
    except gripper.GripperError as exc:
        for name in (gripper.WIDTH_NPZ, gripper.WIDTH_JSON):
            (derived / name).unlink(missing_ok=True)
        run.skipped("gripper", str(exc))


def _slam_stage(run: _Runner, session_dir: Path) -> None:
    """The declared `slam` stage (server.pipeline.slam.STAGE) until the stage graph runs it."""
    stage, derived = slam.STAGE, session_dir / "derived"
    ctx = StageContext(session_dir, progress=lambda f, m: run.progress(0.85 + 0.15 * f, m))
    upstream = [derived / n for n in (SYNC_JSON, EPISODES_JSON, IMU_NPZ) if (derived / n).exists()]
    try:
        run.stage("slam", stage.inputs(ctx) + upstream, list(stage.outputs), lambda: stage.run(ctx))
    except (StageSkipped, StageRefused) as exc:
        shutil.rmtree(derived / SLAM_DIR, ignore_errors=True)
        kind = "refused" if isinstance(exc, StageRefused) else "skipped"
        run.skipped("slam", f"{kind}: {exc}")


def _episode_records(derived: Path) -> list[EpisodeRecord]:
    path = derived / EPISODES_JSON
    if not path.exists():
        return []
    return TypeAdapter(list[EpisodeRecord]).validate_json(path.read_bytes())


def _summary(session_dir: Path, session_id: str, run: _Runner, sync: SyncResult):
    derived = session_dir / "derived"
    episodes = [
        EpisodeBrief(
            index=r.index,
            valid=r.valid,
            reason=r.reason,
            gopro_start_s=r.gopro_start_s,
            gopro_stop_s=r.gopro_stop_s,
            gopro_frames=0
            if r.gopro_first_frame is None
            else r.gopro_last_frame - r.gopro_first_frame + 1,
        )
        for r in _episode_records(derived)
    ]
    imu = (
        ImuSummary.model_validate_json((derived / IMU_JSON).read_bytes())
        if (derived / IMU_JSON).exists()
        else None
    )
    grip = (
        gripper.GripperSummary.model_validate_json((derived / gripper.WIDTH_JSON).read_bytes())
        if (derived / gripper.WIDTH_JSON).exists()
        else None
    )
    return ProcessSummary(
        session_id=session_id,
        stages=run.reports,
        sync=_brief(sync),
        episodes=episodes,
        imu=imu,
        gripper=grip,
    )


def render_summary_text(summary: ProcessSummary) -> str:
    """A few human-readable lines: stages, sync fit, episodes, gripper width detection."""
    s = summary.sync
    drift = (
        f"{s.drift_ppm:+.1f} ppm"
        if s.drift_known
        else f"unknown ({'one sync phase' if s.windows < 2 else 'sync phases too close'}: up "
        f"to {s.drift_unknown_error_ms:.1f} ms more error at {PLAUSIBLE_DRIFT_PPM:.0f} ppm)"
    )
    lines = [
        f"session {summary.session_id}",
        "stages: "
        + ", ".join(
            f"{r.name} {r.status}" + (f" ({r.detail})" if r.detail else "") for r in summary.stages
        ),
        f"sync: {s.n_matches} matched marker changes in {s.windows} phase(s), drift {drift}, "
        f"uncertainty {s.uncertainty_ms:.2f} ms (sd), feasible width "
        f"{s.feasible_width_ms:.1f} ms, bracket residuals rms "
        f"{s.residual_rms_ms:.1f} ms (max {s.residual_max_ms:.1f})",
        f"episodes: {sum(e.valid for e in summary.episodes)} of {len(summary.episodes)} valid",
    ]
    for e in summary.episodes:
        state = "valid" if e.valid else f"invalid: {e.reason}"
        lines.append(
            f"  #{e.index}: GoPro {e.gopro_start_s:.3f}-{e.gopro_stop_s:.3f} s, "
            f"{e.gopro_frames} frames, {state}"
        )
    if summary.imu is not None:
        lines.append(f"imu: {summary.imu.samples} samples at {summary.imu.rate_hz:.0f} Hz")
    if summary.gripper is not None:
        g = summary.gripper
        lines.append(f"gripper width: detected in {g.detection_rate:.0%} of {g.frames} frames")
    lines += _slam_lines(summary)
    return "\n".join(lines)


def _slam_lines(summary: ProcessSummary) -> list[str]:
    report = next((r for r in summary.stages if r.name == "slam"), None)
    return [f"slam: {report.detail}"] if report is not None and report.detail else []
