"""Run an export: plan, write beside the destination, record provenance, rename into place.

The dataset is built in `.<name>.partial-<pid>/` next to `--out` (with its scratch files)
and renamed to `--out` only when complete and verified; a failure, a cancel or a kill
leaves nothing at `--out`, and a later export removes the partial folders of processes
that no longer run. The provenance (`<out>.provenance.json`) records the sessions, their
stage versions, sync and SLAM figures, what was left out, the options and the tool version.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from pydantic import BaseModel

from server.exports import inpaint
from server.exports.errors import ExportError
from server.exports.plan import ExportPlan, SessionInputs, plan_export
from server.exports.registry import get_format
from server.exports.spec import EpisodeChoice, ExportOptions, ExportStats, Progress
from server.pipeline import derived
from server.storage import fsync_dir
from shared.manifest import write_atomic
from shared.processes import pid_alive

PARTIAL = ".partial-"


class SessionProvenance(BaseModel):
    session_id: str
    device_id: str
    stage_versions: dict[str, int]
    sync: dict
    slam: dict | None
    filter_stats: dict | None


class EpisodeProvenance(BaseModel):
    session_id: str
    source_episode: int
    frames: int
    first_gopro_frame: int
    tactile_gap_frames: int


class Provenance(BaseModel):
    format: str
    tool_version: str
    created_at: datetime
    episodes_choice: EpisodeChoice
    sessions: list[SessionProvenance]
    episodes: list[EpisodeProvenance]
    left_out: list[str]
    options: ExportOptions
    stats: ExportStats
    bimanual: dict | None = None  # the pairing of two grippers (server/exports/bimanual.py)
    tag_inpainting: dict | None = None  # per session (server/exports/inpaint.py)


class ExportResult(BaseModel):
    path: Path
    provenance_path: Path
    provenance: Provenance
    bytes: int


def tool_version() -> str:
    try:
        return version("vitamin")
    except PackageNotFoundError:
        return "unknown"


def provenance_path(out: Path) -> Path:
    return out.parent / f"{out.name}.provenance.json"


def remove_stale_partials(out: Path) -> None:
    for p in out.parent.glob(f".{out.name}{PARTIAL}*"):
        pid = p.name.rsplit(PARTIAL, 1)[-1]
        if pid.isdigit() and not pid_alive(int(pid)):
            shutil.rmtree(p, ignore_errors=True)


def _session_provenance(s: SessionInputs) -> SessionProvenance:
    stamps_path = s.session_dir / "derived" / derived.STAMPS
    stamps = json.loads(stamps_path.read_bytes()) if stamps_path.exists() else {"stages": {}}
    sync = s.sync.model_dump(
        include={"scale", "offset_ns", "drift_ppm", "drift_known", "n_matches",
                 "residual_rms_ms", "uncertainty_ms", "feasible_width_ms"}
    )  # fmt: skip
    return SessionProvenance(
        session_id=s.session_id,
        device_id=s.manifest.device_id,
        stage_versions={k: v["version"] for k, v in stamps.get("stages", {}).items()},
        sync=sync,
        slam=s.slam,
        filter_stats=(s.filter or {}).get("stats"),
    )


def make_provenance(plan: ExportPlan, which, options, stats) -> Provenance:
    return Provenance(
        format=plan.format.name,
        tool_version=tool_version(),
        created_at=datetime.now(UTC),
        episodes_choice=which,
        sessions=[_session_provenance(s) for s in plan.sessions],
        episodes=[
            EpisodeProvenance(
                session_id=e.session.session_id,
                source_episode=e.source_index,
                frames=len(e),
                first_gopro_frame=int(e.frames[0]),
                tactile_gap_frames=e.tactile_gaps,
            )
            for e in plan.episodes
        ],
        left_out=plan.dropped,
        options=options,
        stats=stats,
        bimanual=plan.bimanual,
        tag_inpainting=inpaint.provenance(plan, options),
    )


def size_of(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _move_into_place(new: Path, out: Path, partial: Path) -> None:
    """Rename the finished dataset to `out`; an old one (--force) goes only after."""
    old = None
    if out.exists() or out.is_symlink():
        old = partial / "replaced"
        os.replace(out, old)
    os.replace(new, out)
    fsync_dir(out.parent)


def _write_failure(exc: OSError, out: Path) -> str:
    """One line for a failed write (the partial folder is removed by the caller)."""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return f"disk full while writing {out.name} in {out.parent}; nothing was kept"
    if exc.errno == errno.EFBIG:
        return (f"a file of {out.name} grew too large for {out.parent} (the file system's or "
                "the process's file size limit); nothing was kept")  # fmt: skip
    return f"writing {out.name} failed: {exc.strerror or exc}; nothing was kept"


def export_sessions(
    session_dirs: list[Path],
    format_name: str,
    out: Path,
    *,
    episodes: EpisodeChoice | None = None,
    force: bool = False,
    options: ExportOptions | None = None,
    progress: Progress | None = None,
) -> ExportResult:
    """Write one dataset from the sessions; raises ExportError (nothing left at `out`)."""
    fmt = get_format(format_name)
    options = options or ExportOptions()
    progress = progress or (lambda f, m: None)
    out = Path(out).absolute()
    if (out.exists() or out.is_symlink()) and not force:
        raise ExportError(f"{out} exists (give --force to replace it)")
    plan = plan_export(session_dirs, fmt, episodes, options)
    which = episodes or fmt.default_episodes
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(out)
    partial = out.parent / f".{out.name}{PARTIAL}{os.getpid()}"
    shutil.rmtree(partial, ignore_errors=True)
    scratch = partial / "scratch"
    scratch.mkdir(parents=True)
    dest = partial / out.name
    try:
        if not fmt.is_file:
            dest.mkdir()
        stats = fmt.write(plan, dest, scratch, options, progress)
        shutil.rmtree(scratch)
        prov = make_provenance(plan, which, options, stats)
        write_atomic(partial / "provenance.json", prov.model_dump_json(indent=2).encode())
        _move_into_place(dest, out, partial)
        os.replace(partial / "provenance.json", provenance_path(out))
    except ImportError as exc:
        raise ExportError(f"the export extra is not installed ({exc}): pip install "
                          "'vitamin[export]'") from exc  # fmt: skip
    except OSError as exc:
        raise ExportError(_write_failure(exc, out)) from exc
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    progress(1.0, "done")
    return ExportResult(
        path=out, provenance_path=provenance_path(out), provenance=prov, bytes=size_of(out)
    )
