"""The FastAPI application factory."""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from server.api import exports as exports_api
from server.api import runs as runs_api
from server.api import sessions as sessions_api
from server.api import uploads as uploads_api
from server.catalog import Catalog
from server.config import ServerSettings
from server.context import ServerContext
from server.errors import ServiceError
from server.job_kinds import JOB_KINDS
from server.jobs import EmbeddedExecutor, Executor
from server.sessions import release_unfinished_checks
from server.storage import DataRoot
from server.web import exports_page, jobs_page, pages, runs_page, sync_page

log = logging.getLogger(__name__)

API_VERSION = "1"


def _make_executor(settings: ServerSettings, catalog: Catalog, root: DataRoot) -> Executor:
    if settings.executor == "ray":
        from server.jobs_ray import RayExecutor  # the scale extra

        return RayExecutor(
            catalog,
            root,
            JOB_KINDS,
            settings.ray_address,
            lease_s=settings.job_lease_s,
            cancel_grace_s=settings.job_cancel_grace_s,
        )
    return EmbeddedExecutor(
        catalog,
        root,
        JOB_KINDS,
        workers=settings.job_workers,
        lease_s=settings.job_lease_s,
        cancel_grace_s=settings.job_cancel_grace_s,
    )


def create_app(settings: ServerSettings | None = None, executor: Executor | None = None) -> FastAPI:
    settings = settings or ServerSettings()
    root = DataRoot(settings.data).init()
    catalog = Catalog(settings.resolved_database_url())
    version = catalog.migrate()
    executor = executor or _make_executor(settings, catalog, root)
    ctx = ServerContext(settings=settings, root=root, catalog=catalog, executor=executor)

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        uploads_api.expire_stale_uploads(ctx, settings.upload_expiry_days * 86400)
        release_unfinished_checks(catalog)
        executor.start()
        log.info("serving data root %s (catalog version %d)", root.root, version)
        yield
        executor.stop()
        catalog.dispose()

    app = FastAPI(
        title="ViTaMIn processing server",
        version=f"{API_VERSION}.0",
        description="Sessions from the recorder (tus uploads), GoPro files, jobs. "
        "Every /api call needs `Authorization: Bearer <token>`.",
        lifespan=lifespan,
        docs_url=None,  # the interactive pages load scripts from a CDN; /openapi.json stays
        redoc_url=None,
    )
    app.state.ctx = ctx
    app.state.catalog = catalog
    app.add_exception_handler(ServiceError, _service_error)
    app.include_router(sessions_api.router)
    app.include_router(uploads_api.router)
    app.include_router(exports_api.router)
    app.include_router(pages.router)
    app.mount("/static", pages.static, name="static")
    app.include_router(sync_page.router)
    app.include_router(exports_page.router)
    app.include_router(jobs_page.router)
    app.include_router(runs_api.router)
    app.include_router(runs_page.router)

    @app.get("/healthz", include_in_schema=False)
    def healthz() -> dict[str, str]:
        return {"status": "ok"}

    return app


async def _service_error(request: Request, exc: ServiceError) -> JSONResponse:
    headers = dict(exc.headers)
    if request.url.path.startswith(uploads_api.router.prefix):
        headers.update(uploads_api.TUS_HEADERS)
    return JSONResponse({"detail": exc.message}, status_code=exc.status, headers=headers)
