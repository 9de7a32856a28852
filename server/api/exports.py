"""Exports and named datasets: `/api/v1/exports`, `/api/v1/datasets`; user tokens only."""

from __future__ import annotations

import tarfile
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Literal

from fastapi import APIRouter, Depends
from fastapi.responses import FileResponse, Response, StreamingResponse
from pydantic import BaseModel, Field

from server.context import ServerContext, get_context
from server.errors import Conflict, NotFound
from server.exports import datasets
from server.exports.errors import ExportError
from server.exports.listing import ExportView, export_path, list_exports
from server.exports.registry import FORMATS
from server.exports.spec import ExportOptions
from server.security import Principal, authenticate, require_user
from server.sessions import JobView, job_view

router = APIRouter(prefix="/api/v1", tags=["exports"])


class ExportRequest(BaseModel):
    format: Literal["umi", "lerobot", "pretrain"]
    name: str = Field(pattern=datasets.NAME_PATTERN, description="under <data root>/exports/")
    session_ids: list[str] = Field(min_length=1, max_length=1000)
    episodes: Literal["valid", "all"] | None = None
    task: str = Field("", max_length=500)
    force: bool = False
    options: ExportOptions | None = None


class DatasetRequest(BaseModel):
    name: str = Field(pattern=datasets.NAME_PATTERN)
    format: Literal["umi", "lerobot", "pretrain"]
    task: str = Field(min_length=1, max_length=500)
    device: str | None = Field(None, max_length=128)
    since: datetime | None = None
    options: ExportOptions | None = None


class FormatView(BaseModel):
    name: str
    description: str
    needs: list[str]
    default_episodes: str


def _user(principal: Principal = Depends(authenticate)) -> Principal:
    require_user(principal)
    return principal


@router.get("/export-formats", response_model=list[FormatView])
def formats(_: Principal = Depends(_user)) -> list[FormatView]:
    return [
        FormatView(
            name=f.name,
            description=f.description,
            needs=list(f.needs),
            default_episodes=f.default_episodes,
        )  # fmt: skip
        for f in FORMATS.values()
    ]


@router.get("/exports", response_model=list[ExportView])
def exports(
    _: Principal = Depends(_user), ctx: ServerContext = Depends(get_context)
) -> list[ExportView]:
    return list_exports(ctx.root)


@router.post("/exports", response_model=JobView, status_code=202)
def queue_export(
    body: ExportRequest, _: Principal = Depends(_user), ctx: ServerContext = Depends(get_context)
) -> JobView:
    """Queue an export job; its progress is the job's (GET /api/v1/jobs/{id})."""
    params = body.model_dump(mode="json", exclude_none=True)
    queue = ctx.queue
    with ctx.catalog.session() as db:
        view = job_view(queue.add(db, "export", None, **params))
    queue.wake()
    return view


def _tar_chunks(folder: Path) -> Iterator[bytes]:
    class Sink:
        def __init__(self) -> None:
            self.parts: list[bytes] = []

        def write(self, b: bytes) -> int:
            self.parts.append(bytes(b))
            return len(b)

    sink = Sink()
    with tarfile.open(fileobj=sink, mode="w|") as tar:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                tar.add(p, arcname=str(p.relative_to(folder.parent)))
                yield b"".join(sink.parts)
                sink.parts.clear()
    yield b"".join(sink.parts)


@router.get("/exports/{name:path}/download")
def download(
    name: str, _: Principal = Depends(_user), ctx: ServerContext = Depends(get_context)
) -> Response:
    """The dataset file, or a folder dataset as a tar stream."""
    try:
        path = export_path(ctx.root, name)
    except ExportError as exc:
        raise NotFound(str(exc)) from exc
    if path.is_file():
        return FileResponse(path, filename=path.name, media_type="application/zip")
    headers = {"Content-Disposition": f'attachment; filename="{path.name}.tar"'}
    return StreamingResponse(_tar_chunks(path), media_type="application/x-tar", headers=headers)


@router.get("/datasets", response_model=list[datasets.Dataset])
def dataset_list(
    _: Principal = Depends(_user), ctx: ServerContext = Depends(get_context)
) -> list[datasets.Dataset]:
    return datasets.list_datasets(ctx.root)


@router.post("/datasets", response_model=JobView, status_code=202)
def dataset_create(
    body: DatasetRequest, _: Principal = Depends(_user), ctx: ServerContext = Depends(get_context)
) -> JobView:
    """Define a dataset and queue its first build."""
    try:
        datasets.create(
            ctx.root, body.name, body.format, body.task, body.device, body.since, body.options
        )
    except ExportError as exc:
        raise Conflict(str(exc)) from exc
    queue = ctx.queue
    with ctx.catalog.session() as db:
        view = job_view(queue.add(db, "dataset", None, name=body.name))
    queue.wake()
    return view
