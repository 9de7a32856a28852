"""The exports page: every export (size, episodes, frames, download) and named dataset."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from server.context import ServerContext, get_context
from server.exports.datasets import list_datasets
from server.exports.listing import list_exports
from server.exports.registry import FORMATS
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
    )
