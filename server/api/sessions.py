"""Sessions, their files and jobs: `/api/v1/sessions`, `/api/v1/jobs`, `/api/v1/whoami`."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Depends, Path, Request
from pydantic import BaseModel
from sqlalchemy import select

from server.catalog import JOB_ID_MAX, Job
from server.context import ServerContext, get_context
from server.errors import Conflict, NotFound, TooLarge
from server.jobs import JobFinished, UnknownJob
from server.security import Principal, authenticate, require_user
from server.sessions import (
    FileView,
    JobView,
    SessionSummary,
    SessionView,
    get_session,
    job_view,
    list_sessions,
    put_manifest,
    session_view,
)
from shared.manifest import SessionId, SessionManifest

router = APIRouter(prefix="/api/v1", tags=["sessions"])


class WhoAmI(BaseModel):
    kind: str
    name: str


class JobRequest(BaseModel):
    kind: Literal["ingest", "process"]


def limit_body(request: Request, ctx: ServerContext = Depends(get_context)) -> None:
    """Refuse a JSON body over the limit before reading it."""
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > ctx.settings.max_manifest_bytes:
        raise TooLarge(f"body of {length} bytes exceeds {ctx.settings.max_manifest_bytes}")


@router.get("/whoami", response_model=WhoAmI)
def whoami(principal: Principal = Depends(authenticate)) -> WhoAmI:
    return WhoAmI(kind=principal.kind, name=principal.name)


@router.get("/sessions", response_model=list[SessionSummary])
def sessions(
    principal: Principal = Depends(authenticate), ctx: ServerContext = Depends(get_context)
) -> list[SessionSummary]:
    return list_sessions(ctx.catalog, principal)


@router.get("/sessions/{session_id}", response_model=SessionView)
def session(
    session_id: SessionId,
    principal: Principal = Depends(authenticate),
    ctx: ServerContext = Depends(get_context),
) -> SessionView:
    with ctx.catalog.session() as s:
        return session_view(s, get_session(s, principal, session_id))


@router.put(
    "/sessions/{session_id}/manifest",
    response_model=SessionView,
    dependencies=[Depends(limit_body)],
)
def upload_manifest(
    session_id: SessionId,
    manifest: SessionManifest,
    principal: Principal = Depends(authenticate),
    ctx: ServerContext = Depends(get_context),
) -> SessionView:
    """Create or update a session from its manifest (partial while recording, then final)."""
    return put_manifest(ctx.catalog, ctx.root, principal, session_id, manifest, ctx.queue)


@router.get("/sessions/{session_id}/files", response_model=list[FileView])
def files(
    session_id: SessionId,
    principal: Principal = Depends(authenticate),
    ctx: ServerContext = Depends(get_context),
) -> list[FileView]:
    with ctx.catalog.session() as s:
        return session_view(s, get_session(s, principal, session_id)).files


@router.post("/sessions/{session_id}/jobs", response_model=JobView, status_code=202)
def queue_job(
    session_id: SessionId,
    body: JobRequest,
    principal: Principal = Depends(authenticate),
    ctx: ServerContext = Depends(get_context),
) -> JobView:
    """Queue (or re-run) a session's verification or processing; user tokens only."""
    require_user(principal)
    with ctx.catalog.session() as s:
        get_session(s, principal, session_id)
        view = job_view(ctx.queue.add(s, body.kind, session_id))
    ctx.queue.wake()
    return view


@router.get("/jobs/{job_id}", response_model=JobView)
def job(
    job_id: int = Path(..., ge=1, le=JOB_ID_MAX),
    principal: Principal = Depends(authenticate),
    ctx: ServerContext = Depends(get_context),
) -> JobView:
    with ctx.catalog.session() as s:
        row = s.get(Job, job_id)
        if row is None:
            raise NotFound(f"no job {job_id}")
        if row.session_id is not None:
            get_session(s, principal, row.session_id)
        else:
            require_user(principal)
        return job_view(row)


@router.post("/jobs/{job_id}/cancel", response_model=JobView, status_code=202)
def cancel_job(
    job_id: int = Path(..., ge=1, le=JOB_ID_MAX),
    principal: Principal = Depends(authenticate),
    ctx: ServerContext = Depends(get_context),
) -> JobView:
    """Cancel a job (user tokens only): a queued one at once (`cancelled`), a running one
    soon (`cancelling`, then `cancelled`); 409 for one that has ended."""
    require_user(principal)
    try:
        ctx.queue.cancel(ctx.catalog, ctx.root, job_id)
    except UnknownJob as exc:
        raise NotFound(str(exc)) from exc
    except JobFinished as exc:
        raise Conflict(str(exc)) from exc
    with ctx.catalog.session() as s:
        return job_view(s.get(Job, job_id))


@router.get("/jobs", response_model=list[JobView])
def jobs(
    principal: Principal = Depends(authenticate), ctx: ServerContext = Depends(get_context)
) -> list[JobView]:
    require_user(principal)
    with ctx.catalog.session() as s:
        return [job_view(j) for j in s.scalars(select(Job).order_by(Job.id.desc()).limit(200))]
