"""What every request handler needs: settings, data root, catalog and job executor."""

from __future__ import annotations

from dataclasses import dataclass, field

from fastapi import Request

from server.catalog import Catalog
from server.config import ServerSettings
from server.job_kinds import JOB_KINDS
from server.jobs import Executor, JobQueue, KindTable
from server.storage import DataRoot


@dataclass
class ServerContext:
    settings: ServerSettings
    root: DataRoot
    catalog: Catalog
    executor: Executor
    live: dict = field(default_factory=dict)  # per-upload state of api.uploads
    kinds: KindTable = field(default_factory=lambda: JOB_KINDS)

    @property
    def queue(self) -> JobQueue:
        """Where requests queue jobs: the configured attempts, and a wake-up for the executor."""
        return JobQueue(self.kinds, self.settings.job_max_attempts, self.executor.wake)


def get_context(request: Request) -> ServerContext:
    return request.app.state.ctx
