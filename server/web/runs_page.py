"""Training pages: `/runs` (the runs and a form to start one) and `/runs/{id}` (state, loss
curves, artifacts, log)."""

from __future__ import annotations

import json

from fastapi import APIRouter, Depends, Form, Request
from fastapi.responses import RedirectResponse, Response

from server.api.runs import RunRequest, _folder, run_view, start_run, stop_run
from server.context import ServerContext, get_context
from server.errors import ServiceError
from server.web.pages import _render, _sign_in_redirect, _user
from server.web.plots import line_svg

router = APIRouter(include_in_schema=False)
LOG_TAIL_LINES = 200


def _trainer_defaults() -> tuple[dict[str, str], dict[str, str]]:
    from server.trainers.plugin import discover

    found, broken = discover()
    defaults = {}
    for name, trainer in found.items():
        try:
            defaults[name] = trainer.config_model().model_dump_json(indent=2)
        except ValueError:  # required fields (command): start from the schema's names
            required = trainer.config_model.model_json_schema().get("required", [])
            defaults[name] = json.dumps({k: "" for k in required}, indent=2)
    return defaults, broken


def _exports(ctx: ServerContext) -> list[str]:
    if not ctx.root.exports.is_dir():
        return []
    return sorted(p.name for p in ctx.root.exports.iterdir() if not p.name.startswith("."))


def _runs_page(request: Request, ctx: ServerContext, status: int = 200, **extra) -> Response:
    from server.trainers import runs

    defaults, broken = _trainer_defaults()
    return _render(
        "runs.html",
        status,
        user=_user(request, ctx),
        runs=runs.list_runs(ctx.root.runs),
        defaults=defaults,
        broken=broken,
        exports=_exports(ctx),
        **extra,
    )


@router.get("/runs")
def runs_page(request: Request, ctx: ServerContext = Depends(get_context)) -> Response:
    if _user(request, ctx) is None:
        return _sign_in_redirect()
    return _runs_page(request, ctx)


@router.post("/runs")
def start_run_form(
    request: Request,
    trainer: str = Form(...),
    dataset: str = Form(...),
    config: str = Form("{}"),
    ctx: ServerContext = Depends(get_context),
) -> Response:
    if _user(request, ctx) is None:
        return _sign_in_redirect()
    try:
        values = json.loads(config or "{}")
        body = RunRequest(trainer=trainer, dataset=dataset, config=values)
        view = start_run(ctx, body)
    except (ValueError, ServiceError) as exc:
        message = exc.message if isinstance(exc, ServiceError) else f"config: {exc}"
        return _runs_page(request, ctx, 422, error=message, chosen=trainer, config_text=config)
    return RedirectResponse(f"/runs/{view.id}", status_code=303)


@router.get("/runs/{run_id}")
def run_page(run_id: str, request: Request, ctx: ServerContext = Depends(get_context)) -> Response:
    from server.trainers import runs

    user = _user(request, ctx)
    if user is None:
        return _sign_in_redirect()
    try:
        folder = _folder(ctx, run_id)
    except ServiceError as exc:
        return _render("error.html", exc.status, user=user, message=exc.message)
    metrics = runs.read_metrics(folder)
    try:
        log = (folder / runs.LOG).read_text(errors="replace").splitlines()[-LOG_TAIL_LINES:]
    except OSError:
        log = []
    return _render(
        "run.html", user=user, run=run_view(folder, True), plots=_plots(metrics), log=log
    )


@router.post("/runs/{run_id}/cancel")
def cancel_form(run_id: str, request: Request, ctx: ServerContext = Depends(get_context)):
    if _user(request, ctx) is None:
        return _sign_in_redirect()
    try:
        stop_run(ctx, _folder(ctx, run_id))
    except ServiceError as exc:
        return _render("error.html", exc.status, user=_user(request, ctx), message=exc.message)
    return RedirectResponse(f"/runs/{run_id}", status_code=303)


def _plots(metrics: list[dict[str, float]]) -> dict[str, str]:
    """One curve per metric over the steps (loss first)."""
    names = sorted(
        {k for row in metrics for k in row} - {"step", "time"}, key=lambda k: k != "loss"
    )
    plots = {}
    for name in names:
        points = [(row["step"], row[name]) for row in metrics if name in row and "step" in row]
        if len(points) > 1:
            plots[name] = line_svg(points[:: max(1, len(points) // 2000)], x_label="step",
                                   y_label=name)  # fmt: skip
    return plots
