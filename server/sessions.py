"""Sessions on the server: manifests in, files accepted, completion, job hand-offs.

A segment is accepted only when its SHA-256 equals the manifest's and it is a complete
MCAP file; a session is complete when its final manifest (`ended_at` set) names only
accepted segments. Completing a session queues its verification (`ingest`); a verified
session with a GoPro recording queues `process`.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Callable
from datetime import datetime
from pathlib import Path

from pydantic import BaseModel, Field
from sqlalchemy import select
from sqlalchemy.orm import Session

from server import gopro
from server.catalog import Catalog, FileRow, Job, SessionRow, Upload, now
from server.errors import ChecksumMismatch, Conflict, Forbidden, NotFound, Unprocessable
from server.jobs import enqueue
from server.security import Principal
from server.storage import DataRoot, move_into_place
from shared.manifest import SessionManifest, is_segment_name, write_manifest
from shared.mcapio import is_complete

log = logging.getLogger(__name__)

GOPRO_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}\.(mp4|MP4)$")
Wake = Callable[[], None]


class FileView(BaseModel):
    kind: str
    name: str
    bytes: int
    sha256: str | None
    state: str
    accepted_at: float | None = None
    meta: dict | None = None
    received: int | None = Field(None, description="bytes received so far, while uploading")


class JobView(BaseModel):
    id: int
    kind: str
    state: str
    progress: float
    message: str
    attempts: int
    error: str | None
    created_at: float
    started_at: float | None
    finished_at: float | None


class SessionSummary(BaseModel):
    session_id: str
    device_id: str
    started_at: str
    ended_at: str | None
    duration_s: float | None
    episodes: int
    status: str


class SessionView(SessionSummary):
    files: list[FileView]
    jobs: list[JobView]


def file_kind(name: str) -> str | None:
    if is_segment_name(name):
        return "segment"
    if GOPRO_NAME_RE.match(name):
        return "gopro"
    return None


# --- views -----------------------------------------------------------------------------


def summary(row: SessionRow) -> SessionSummary:
    return SessionSummary(
        session_id=row.id,
        device_id=row.device_id,
        started_at=row.started_at,
        ended_at=row.ended_at,
        duration_s=row.duration_s,
        episodes=row.episodes,
        status=row.status,
    )


def file_view(f: FileRow, received: int | None = None) -> FileView:
    return FileView(
        kind=f.kind,
        name=f.name,
        bytes=f.bytes,
        sha256=f.sha256 or f.expected_sha256,
        state=f.state,
        accepted_at=f.accepted_at,
        meta=json.loads(f.meta_json) if f.meta_json else None,
        received=received if f.state != "accepted" else None,
    )


def job_view(j: Job) -> JobView:
    return JobView(
        id=j.id,
        kind=j.kind,
        state=j.state,
        progress=j.progress,
        message=j.message,
        attempts=j.attempts,
        error=j.error,
        created_at=j.created_at,
        started_at=j.started_at,
        finished_at=j.finished_at,
    )


def session_view(s: Session, row: SessionRow) -> SessionView:
    files = s.scalars(
        select(FileRow).where(FileRow.session_id == row.id).order_by(FileRow.kind, FileRow.name)
    ).all()
    jobs = s.scalars(select(Job).where(Job.session_id == row.id).order_by(Job.id)).all()
    open_uploads = s.scalars(
        select(Upload)
        .where(Upload.session_id == row.id, Upload.state == "open")
        .order_by(Upload.updated_at)
    ).all()
    received = {u.name: u.offset for u in open_uploads}  # the latest upload of each name
    return SessionView(
        **summary(row).model_dump(),
        files=[file_view(f, received.get(f.name)) for f in files],
        jobs=[job_view(j) for j in jobs],
    )


def list_sessions(catalog: Catalog, principal: Principal) -> list[SessionSummary]:
    with catalog.session() as s:
        q = select(SessionRow).order_by(SessionRow.started_at.desc())
        if not principal.is_user:
            q = q.where(SessionRow.device_id == principal.name)
        return [summary(r) for r in s.scalars(q).all()]


def get_session(s: Session, principal: Principal, session_id: str) -> SessionRow:
    row = s.get(SessionRow, session_id)
    if row is None:
        raise NotFound(f"no session {session_id!r}")
    if not principal.may_access(row.device_id):
        raise Forbidden(
            f"device {principal.name!r} may not touch sessions of device {row.device_id!r}"
        )
    return row


# --- manifests -------------------------------------------------------------------------


def put_manifest(
    catalog: Catalog,
    root: DataRoot,
    principal: Principal,
    session_id: str,
    manifest: SessionManifest,
    wake: Wake | None = None,
) -> SessionView:
    """Create or update a session from its (partial or final) manifest."""
    if manifest.session_id != session_id:
        raise Unprocessable(f"manifest is for session {manifest.session_id!r}, not {session_id!r}")
    if not principal.may_access(manifest.device_id):
        raise Forbidden(
            f"device {principal.name!r} may not upload sessions of device {manifest.device_id!r}"
        )
    with catalog.session() as s:
        row = s.get(SessionRow, session_id)
        if row is not None and row.device_id != manifest.device_id:
            raise Conflict(f"session {session_id!r} belongs to device {row.device_id!r}")
        files = _segment_rows(s, session_id)
        _check_manifest_against(row, files, manifest)
        root.raw_dir(session_id).mkdir(parents=True, exist_ok=True)
        write_manifest(root.raw_dir(session_id), manifest)
        row = row or SessionRow(id=session_id, device_id=manifest.device_id, status="receiving")
        _apply_manifest(row, manifest)
        s.add(row)
        s.flush()  # the session row first: files refer to it
        _sync_segment_rows(s, session_id, files, manifest)
        s.flush()
        queued = _complete_if_done(s, row)
        view = session_view(s, row)
    log.info("manifest for %s stored (%d segments)", session_id, len(manifest.segments))
    if queued and wake:
        wake()
    return view


def _segment_rows(s: Session, session_id: str) -> dict[str, FileRow]:
    rows = s.scalars(
        select(FileRow).where(FileRow.session_id == session_id, FileRow.kind == "segment")
    ).all()
    return {f.name: f for f in rows}


def _check_manifest_against(
    row: SessionRow | None, files: dict[str, FileRow], manifest: SessionManifest
) -> None:
    listed = {seg.file: seg for seg in manifest.segments}
    if len(listed) != len(manifest.segments):
        raise Unprocessable("the manifest names a segment twice")
    for name, f in files.items():
        seg = listed.get(name)
        if f.state != "accepted":
            continue
        if seg is None:
            raise Conflict(f"{name} was accepted but the manifest no longer names it")
        if seg.sha256 != f.sha256 or seg.bytes != f.bytes:
            raise Conflict(
                f"{name} was accepted with sha256 {f.sha256} ({f.bytes} bytes); "
                f"the manifest now says {seg.sha256} ({seg.bytes} bytes)"
            )
    if row is not None and row.status != "receiving" and set(listed) != set(files):
        raise Conflict(f"session {row.id!r} is already complete; its segments cannot change")


def _apply_manifest(row: SessionRow, manifest: SessionManifest) -> None:
    row.started_at = _iso(manifest.started_at)
    row.ended_at = _iso(manifest.ended_at) if manifest.ended_at else None
    row.duration_s = (
        (manifest.ended_at - manifest.started_at).total_seconds() if manifest.ended_at else None
    )
    row.episodes = len(manifest.episodes)


def _iso(dt: datetime) -> str:
    return dt.isoformat().replace("+00:00", "Z")


def _sync_segment_rows(
    s: Session, session_id: str, files: dict[str, FileRow], manifest: SessionManifest
) -> None:
    listed = {seg.file for seg in manifest.segments}
    for name, f in files.items():
        if name not in listed:
            s.delete(f)  # only pending ones reach here (checked above)
    for seg in manifest.segments:
        f = files.get(seg.file)
        if f is None:
            s.add(
                FileRow(
                    session_id=session_id,
                    kind="segment",
                    name=seg.file,
                    bytes=seg.bytes,
                    expected_sha256=seg.sha256,
                    state="pending",
                )
            )
        elif f.state != "accepted":
            f.bytes, f.expected_sha256 = seg.bytes, seg.sha256


def _complete_if_done(s: Session, row: SessionRow) -> bool:
    """Mark the session complete and queue its verification once everything is in."""
    if row.status != "receiving" or row.ended_at is None:
        return False
    segments = _segment_rows(s, row.id).values()
    if any(f.state != "accepted" for f in segments):
        return False
    row.status = "complete"
    enqueue(s, "ingest", row.id)
    log.info("session %s complete (%d segments)", row.id, len(segments))
    return True


# --- files -----------------------------------------------------------------------------


def accepted_file(s: Session, session_id: str, kind: str, name: str) -> FileRow | None:
    f = s.scalars(
        select(FileRow).where(
            FileRow.session_id == session_id, FileRow.kind == kind, FileRow.name == name
        )
    ).first()
    return f if f is not None and f.state == "accepted" else None


def segment_expectation(s: Session, session_id: str, name: str) -> FileRow:
    f = s.scalars(
        select(FileRow).where(
            FileRow.session_id == session_id, FileRow.kind == "segment", FileRow.name == name
        )
    ).first()
    if f is None:
        raise Conflict(
            f"the manifest of {session_id} does not name {name}; send the manifest first"
        )
    return f


def accept_segment(
    catalog: Catalog,
    root: DataRoot,
    session_id: str,
    name: str,
    part: Path,
    sha256: str,
    wake: Wake | None = None,
) -> None:
    """A fully received segment: check it against the manifest and move it into `raw/`."""
    with catalog.session() as s:
        f = segment_expectation(s, session_id, name)
        if f.state == "accepted":
            part.unlink(missing_ok=True)
            return
        if sha256 != f.expected_sha256:
            raise ChecksumMismatch(
                f"{name}: SHA-256 of the received bytes is {sha256}, the manifest says "
                f"{f.expected_sha256}"
            )
        if not is_complete(part):
            raise Unprocessable(f"{name} is not a complete MCAP file (truncated or not MCAP)")
        move_into_place(part, root.raw_dir(session_id) / name)
        f.sha256, f.state, f.accepted_at = sha256, "accepted", now()
        queued = _complete_if_done(s, s.get(SessionRow, session_id))
    log.info("%s/%s accepted (sha256 %s)", session_id, name, sha256[:12])
    if queued and wake:
        wake()


def accept_gopro(
    catalog: Catalog,
    root: DataRoot,
    session_id: str,
    name: str,
    part: Path,
    sha256: str,
    wake: Wake | None = None,
) -> FileView:
    """A fully received GoPro file: it must be a video; identical re-sends are no-ops."""
    with catalog.session() as s:
        existing = accepted_file(s, session_id, "gopro", name)
        if existing is not None:
            part.unlink(missing_ok=True)
            if existing.sha256 != sha256:
                raise Conflict(f"{name} is already in session {session_id} with other content")
            return file_view(existing)
    try:
        meta = gopro.read_metadata(part)
    except gopro.NotAVideoError as exc:
        part.unlink(missing_ok=True)
        raise Unprocessable(str(exc)) from exc
    move_into_place(part, root.gopro_dir(session_id) / name)
    with catalog.session() as s:
        f = FileRow(
            session_id=session_id,
            kind="gopro",
            name=name,
            bytes=(root.gopro_dir(session_id) / name).stat().st_size,
            sha256=sha256,
            expected_sha256=sha256,
            state="accepted",
            accepted_at=now(),
            meta_json=meta.model_dump_json(),
        )
        s.add(f)
        row = s.get(SessionRow, session_id)
        queued = row.status == "verified"
        if queued:
            enqueue(s, "process", session_id)
        view = file_view(f)
    log.info("%s/gopro/%s accepted (%s, %s)", session_id, name, meta.model, meta.firmware)
    if queued and wake:
        wake()
    return view


def after_ingest(catalog: Catalog, session_id: str, index) -> None:
    """Called by the ingest job: record the verdict and hand over to processing."""
    with catalog.session() as s:
        row = s.get(SessionRow, session_id)
        row.status = "verified" if index.ok else "invalid"
        has_gopro = s.scalars(
            select(FileRow.id).where(FileRow.session_id == session_id, FileRow.kind == "gopro")
        ).first()
        if index.ok and has_gopro is not None:
            enqueue(s, "process", session_id)
