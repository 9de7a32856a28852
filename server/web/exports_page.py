"""The exports page: every export (size, episodes, frames, download) and named dataset."""

from __future__ import annotations

import json

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response
from sqlalchemy import select

from server.catalog import Job
from server.context import ServerContext, get_context
from server.exports.datasets import list_datasets
from server.exports.listing import list_exports
from server.exports.registry import FORMATS
from server.sessions import job_view
from server.web.pages import _render, _sign_in_redirect, _user

router = APIRouter(include_in_schema=False)


@router.get("/exports")
def exports_page(request: Request, ctx: ServerContext = Depends(get_context)) -> Response:
    user = _user(request, ctx)
    if user is None:
        return _sign_in_redirect()
    return _render(
        "exports.html",
        user=user,
        exports=list_exports(ctx.root),
        datasets=list_datasets(ctx.root),
        formats=FORMATS,
        jobs=_export_jobs(ctx),
    )


def _export_jobs(ctx: ServerContext):
    """The latest jobs not of one session (exports, named datasets, training runs), newest
    first; a session's jobs are on its page."""
    with ctx.catalog.session() as db:
        rows = db.scalars(
            select(Job).where(Job.session_id.is_(None)).order_by(Job.id.desc()).limit(20)
        )
        return [(job_view(j), _target(j)) for j in rows]


def _target(job: Job) -> str:
    """What a job writes: its export's name, or the session it was queued for."""
    params = json.loads(job.params_json) if job.params_json else {}
    return str(params.get("name") or job.session_id or "")
