"""The Cancel button of the pages that list jobs (a session's page, the exports page)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Form, Path, Request
from fastapi.responses import RedirectResponse, Response

from server.catalog import JOB_ID_MAX
from server.context import ServerContext, get_context
from server.jobs import JobFinished, UnknownJob
from server.web.pages import _render, _sign_in_redirect, _user

router = APIRouter(include_in_schema=False)
ACTIVE = ("queued", "running")  # the states a Cancel button is shown for


@router.post("/jobs/{job_id}/cancel")
def cancel_form(
    request: Request,
    job_id: int = Path(..., ge=1, le=JOB_ID_MAX),
    back: str = Form("/"),
    ctx: ServerContext = Depends(get_context),
) -> Response:
    user = _user(request, ctx)
    if user is None:
        return _sign_in_redirect()
    try:
        ctx.queue.cancel(ctx.catalog, ctx.root, job_id)
    except UnknownJob as exc:
        return _render("error.html", 404, user=user, message=str(exc))
    except JobFinished as exc:
        return _render("error.html", 409, user=user, message=str(exc))
    local = back.startswith("/") and not back.startswith("//")
    return RedirectResponse(back if local else "/", status_code=303)
