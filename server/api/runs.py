"""Training runs: `/api/v1/trainers`, `/api/v1/runs` (start, list, show, metrics, cancel).

A run trains on an export of this data root (by name); it is a `train` job.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends
from pydantic import BaseModel, Field

from server.context import ServerContext, get_context
from server.errors import NotFound, Unprocessable
from server.security import Principal, authenticate, require_user

router = APIRouter(prefix="/api/v1", tags=["training"])
EXPORT_NAME = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"


class TrainerView(BaseModel):
    name: str
    summary: str
    export_format: str
    config_schema: dict[str, Any]


class TrainersView(BaseModel):
    trainers: list[TrainerView]
    unavailable: dict[str, str]


class RunRequest(BaseModel):
    trainer: str = Field(..., max_length=64)
    dataset: str = Field(..., pattern=EXPORT_NAME, description="an export's name")
    config: dict[str, Any] = Field(default_factory=dict)


class RunView(BaseModel):
    id: str
    trainer: str
    dataset: str
    state: str
    message: str
    created_at: float
    finished_at: float | None
    job_id: int | None
    last_step: int | None
    config: dict[str, Any] | None = None
    artifacts: list[str] = []


def run_view(folder, with_details: bool = False) -> RunView:
    import json

    from server.trainers import runs

    info = runs.load_info(folder)
    view = RunView(**info.model_dump())
    if with_details:
        try:
            view.config = json.loads((folder / runs.CONFIG_JSON).read_bytes())
        except (OSError, ValueError):
            view.config = None
        view.artifacts = sorted(
            str(p.relative_to(folder))
            for p in folder.rglob("*")
            if p.is_file() and not p.name.startswith(".")
        )
    return view


def _folder(ctx: ServerContext, run_id: str):
    from server.trainers import runs
    from server.trainers.plugin import TrainerError

    try:
        folder = runs.run_dir(ctx.root.runs, run_id)
    except TrainerError as exc:
        raise NotFound(str(exc)) from exc
    if not (folder / runs.RUN_JSON).is_file():
        raise NotFound(f"no run {run_id}")
    return folder


@router.get("/trainers", response_model=TrainersView)
def trainers(principal: Principal = Depends(authenticate)) -> TrainersView:
    from server.trainers.plugin import discover

    require_user(principal)
    found, broken = discover()
    views = [
        TrainerView(
            name=t.name,
            summary=t.summary,
            export_format=t.export_format,
            config_schema=t.config_model.model_json_schema(),
        )
        for t in found.values()
    ]
    return TrainersView(trainers=views, unavailable=broken)


def start_run(ctx: ServerContext, body: RunRequest) -> RunView:
    from server.trainers import runs
    from server.trainers.plugin import TrainerError

    try:
        dataset = ctx.root.exports / body.dataset
        if not dataset.exists():
            raise TrainerError(f"no export {body.dataset!r} under {ctx.root.exports}")
        ctx.root.runs.mkdir(parents=True, exist_ok=True)
        info = runs.start_run_job(ctx.catalog, ctx.root.runs, body.trainer, dataset, body.config)
    except TrainerError as exc:
        raise Unprocessable(str(exc)) from exc
    ctx.queue.wake()
    return run_view(runs.run_dir(ctx.root.runs, info.id), with_details=True)


@router.post("/runs", response_model=RunView, status_code=202)
def create_run(
    body: RunRequest,
    principal: Principal = Depends(authenticate),
    ctx: ServerContext = Depends(get_context),
) -> RunView:
    """Validate the config and the export, then queue the run as a `train` job."""
    require_user(principal)
    return start_run(ctx, body)


@router.get("/runs", response_model=list[RunView])
def list_runs(
    principal: Principal = Depends(authenticate), ctx: ServerContext = Depends(get_context)
) -> list[RunView]:
    from server.trainers import runs

    require_user(principal)
    return [RunView(**info.model_dump()) for info in runs.list_runs(ctx.root.runs)]


@router.get("/runs/{run_id}", response_model=RunView)
def get_run(
    run_id: str,
    principal: Principal = Depends(authenticate),
    ctx: ServerContext = Depends(get_context),
) -> RunView:
    require_user(principal)
    return run_view(_folder(ctx, run_id), with_details=True)


@router.get("/runs/{run_id}/metrics", response_model=list[dict[str, float]])
def run_metrics(
    run_id: str,
    principal: Principal = Depends(authenticate),
    ctx: ServerContext = Depends(get_context),
) -> list[dict[str, float]]:
    from server.trainers import runs

    require_user(principal)
    return runs.read_metrics(_folder(ctx, run_id))


@router.post("/runs/{run_id}/cancel", response_model=RunView, status_code=202)
def cancel_run(
    run_id: str,
    principal: Principal = Depends(authenticate),
    ctx: ServerContext = Depends(get_context),
) -> RunView:
    """Ask a run to stop; it keeps its last checkpoint."""
    require_user(principal)
    folder = _folder(ctx, run_id)
    stop_run(ctx, folder)
    return run_view(folder)


def stop_run(ctx: ServerContext, folder) -> None:
    """A run with a live `train` job is stopped by cancelling the job (which raises the
    run's cancel flag in the worker, server.trainers.runs.run_job); one without (run in the
    foreground by `vitamin-server train`) by the flag itself."""
    from server.jobs import JobFinished, UnknownJob
    from server.trainers import runs

    job_id = runs.load_info(folder).job_id
    if job_id is not None:
        try:
            ctx.queue.cancel(ctx.catalog, ctx.root, job_id)
            return
        except (JobFinished, UnknownJob):
            pass
    runs.request_cancel(folder)
