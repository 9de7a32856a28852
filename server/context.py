"""What every request handler needs: settings, data root, catalog and job executor."""

from __future__ import annotations

from dataclasses import dataclass, field

from fastapi import Request

from server.catalog import Catalog
from server.config import ServerSettings
from server.jobs import Executor
from server.storage import DataRoot


@dataclass
class ServerContext:
    settings: ServerSettings
    root: DataRoot
    catalog: Catalog
    executor: Executor
    live: dict = field(default_factory=dict)  # per-upload state of api.uploads

    def wake(self) -> None:
        self.executor.wake()


def get_context(request: Request) -> ServerContext:
    return request.app.state.ctx
