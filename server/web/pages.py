"""Server-rendered pages: sign-in, sessions list, session page with the GoPro upload."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import TypeVar

import numpy as np
from fastapi import APIRouter, Depends, Form, Request
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from jinja2 import Environment, FileSystemLoader, select_autoescape
from pydantic import BaseModel, ValidationError

from server.context import ServerContext, get_context
from server.errors import NotFound, ServiceError
from server.gopro import group_recordings
from server.pipeline.gripper import WIDTH_JSON, WIDTH_NPZ, GripperSummary
from server.pipeline.imu import IMU_JSON, ImuSummary
from server.pipeline.ingest import INDEX_NAME, SessionIndex
from server.security import COOKIE_NAME, Principal, token_from_request, verify_token
from server.sessions import FileView, SessionView, get_session, list_sessions, session_view
from server.web.plots import line_svg
from shared.manifest import SAFE_NAME_PATTERN, SessionId, read_manifest

WEB_DIR = Path(__file__).resolve().parent
router = APIRouter(include_in_schema=False)
_env = Environment(loader=FileSystemLoader(WEB_DIR / "templates"), autoescape=select_autoescape())
static = StaticFiles(directory=WEB_DIR / "static")
BaseModelT = TypeVar("BaseModelT", bound=BaseModel)


class SyncFit(BaseModel):
    scale: float
    offset_ns: int
    drift_ppm: float
    n_matches: int
    residual_rms_ms: float
    residual_max_ms: float
    drift_known: bool | None = None


def _render(name: str, status: int = 200, **context) -> HTMLResponse:
    return HTMLResponse(_env.get_template(name).render(**context), status_code=status)


def _user(request: Request, ctx: ServerContext) -> Principal | None:
    token = token_from_request(request)
    principal = verify_token(ctx.catalog, token) if token else None
    return principal if principal is not None and principal.is_user else None


def _sign_in_redirect() -> RedirectResponse:
    return RedirectResponse("/login", status_code=303)


@router.get("/login")
def login_page() -> HTMLResponse:
    return _render("login.html")


@router.post("/login")
def login(token: str = Form(""), ctx: ServerContext = Depends(get_context)) -> Response:
    principal = verify_token(ctx.catalog, token.strip())
    if principal is None:
        return _render("login.html", 401, error="That token is not valid.")
    if not principal.is_user:
        return _render(
            "login.html", 403, error="That is a device token; sign in with a user token."
        )
    response = RedirectResponse("/", status_code=303)
    response.set_cookie(
        COOKIE_NAME,
        token.strip(),
        httponly=True,
        samesite="strict",
        secure=ctx.settings.cookie_secure,
        max_age=30 * 24 * 3600,
    )
    return response


@router.post("/logout")
def logout() -> Response:
    response = _sign_in_redirect()
    response.delete_cookie(COOKIE_NAME)
    return response


@router.get("/")
def sessions_page(request: Request, ctx: ServerContext = Depends(get_context)) -> Response:
    user = _user(request, ctx)
    if user is None:
        return _sign_in_redirect()
    return _render("sessions.html", user=user, sessions=list_sessions(ctx.catalog, user))


@router.get("/sessions/{session_id}")
def session_page(
    session_id: SessionId, request: Request, ctx: ServerContext = Depends(get_context)
) -> Response:
    user = _user(request, ctx)
    if user is None:
        return _sign_in_redirect()
    try:
        with ctx.catalog.session() as s:
            view = session_view(s, get_session(s, user, session_id))
    except ServiceError as exc:
        return _render("error.html", exc.status, user=user, message=exc.message)
    raw, derived = ctx.root.raw_dir(session_id), ctx.root.derived_dir(session_id)
    index = _model(derived / INDEX_NAME, SessionIndex)
    return _render(
        "session.html",
        user=user,
        s=view,
        manifest=_manifest(raw),
        index=index,
        rate_plots=_rate_plots(index),
        recordings=_recordings(view),
        sync=_sync(derived),
        episodes_derived=_json_list(derived / "episodes.json"),
        gripper=_gripper(derived),
        imu=_model(derived / IMU_JSON, ImuSummary),
    )


@router.get("/sessions/{session_id}/thumbs/{name}")
def thumbnail(
    session_id: SessionId, name: str, request: Request, ctx: ServerContext = Depends(get_context)
) -> Response:
    user = _user(request, ctx)
    stem = name.removesuffix(".jpg")
    if user is None:
        return Response(status_code=401)
    if not name.endswith(".jpg") or not re.fullmatch(SAFE_NAME_PATTERN, stem):
        raise NotFound(f"no thumbnail {name!r}")
    path = ctx.root.derived_dir(session_id) / "thumbs" / name
    if not path.is_file():
        raise NotFound(f"no thumbnail {name!r}")
    return FileResponse(path, media_type="image/jpeg")


def _manifest(raw: Path):
    try:
        return read_manifest(raw)
    except (OSError, ValueError):
        return None


def _rate_plots(index: SessionIndex | None) -> dict[str, str]:
    if index is None:
        return {}
    return {
        s.name: line_svg(s.rate, x_label="s", y_label=f"{s.name} frames/s", zero_line=True)
        for s in index.streams
        if s.rate
    }


def _recordings(view: SessionView) -> list[list[FileView]]:
    files = {f.name: f for f in view.files if f.kind == "gopro"}
    return [[files[p.name] for p in group] for group in group_recordings(map(Path, files))]


def _sync(derived: Path) -> dict | None:
    try:
        data = json.loads((derived / "sync.json").read_bytes())
        fit = SyncFit.model_validate(data)
    except (OSError, ValueError, ValidationError):
        return None
    residuals = [
        (float(r["t_s"]), float(r["residual_ms"]))
        for r in data.get("residuals", [])
        if isinstance(r, dict) and "t_s" in r and "residual_ms" in r
    ]
    plot = line_svg(residuals, x_label="GoPro s", y_label="residual ms", zero_line=True)
    return {"fit": fit, "plot": plot}


def _gripper(derived: Path) -> dict | None:
    summary = _model(derived / WIDTH_JSON, GripperSummary)
    if summary is None:
        return None
    try:
        with np.load(derived / WIDTH_NPZ) as data:
            points = [
                (float(t), float(w) * 1e3)
                for t, w in zip(data["t_s"], data["width_interp_m"], strict=True)
                if np.isfinite(w)
            ]
    except (OSError, ValueError, KeyError):
        points = []
    plot = line_svg(points[:: max(1, len(points) // 2000)], x_label="GoPro s", y_label="width mm")
    return {"summary": summary, "plot": plot}


def _model(path: Path, model: type[BaseModelT]) -> BaseModelT | None:
    try:
        return model.model_validate_json(path.read_bytes())
    except (OSError, ValidationError):
        return None


def _json_list(path: Path) -> list[dict] | None:
    try:
        data = json.loads(path.read_bytes())
    except (OSError, ValueError):
        return None
    return [e for e in data if isinstance(e, dict)] if isinstance(data, list) else None
