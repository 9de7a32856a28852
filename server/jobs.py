"""Background jobs: an `Executor` interface and the embedded default.

The embedded executor keeps its queue in the catalog's `jobs` table and runs jobs in a
process pool inside the server. A running job holds a lease that its worker renews; a job
whose worker died (crash, server killed) loses the lease and is queued again, up to
`max_attempts`. An exception raised by the job itself fails it at once (it would fail
again). Job functions are named in `server.job_kinds.JOB_KINDS`.
"""

from __future__ import annotations

import importlib
import json
import logging
import multiprocessing
import threading
import traceback
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from server.catalog import Catalog, Job, now
from server.storage import DataRoot

log = logging.getLogger(__name__)


class JobError(RuntimeError):
    """A job cannot do its work; the message is shown to the user."""


class Executor(Protocol):
    def start(self) -> None: ...
    def stop(self) -> None: ...
    def wake(self) -> None:
        """A job was queued: look at the queue now."""


def enqueue(
    s: Session,
    kind: str,
    session_id: str | None,
    max_attempts: int = 3,
    params: Mapping[str, Any] | None = None,
) -> Job:
    """Queue a job unless one of that kind with the same parameters is already waiting for
    the session.

    A running one does not count: it may have started before the change that queues this.
    `params` (JSON-serialisable) reach the job function as `JobContext.params`.
    """
    params_json = json.dumps(dict(params), sort_keys=True) if params else None
    existing = s.scalars(
        select(Job).where(
            Job.kind == kind,
            Job.session_id == session_id,
            Job.state == "queued",
            Job.params_json == params_json if params_json else Job.params_json.is_(None),
        )
    ).first()
    if existing is not None:
        return existing
    job = Job(
        kind=kind,
        session_id=session_id,
        max_attempts=max_attempts,
        message="queued",
        params_json=params_json,
    )
    s.add(job)
    s.flush()
    log.info("job %d queued: %s %s", job.id, kind, session_id or "")
    return job


@dataclass
class JobContext:
    """What a job function gets: where the data is, and how to report progress."""

    job_id: int
    kind: str
    session_id: str | None
    root: DataRoot
    catalog: Catalog
    report: Callable[[float, str], None]
    params: dict[str, Any] = field(default_factory=dict)

    def progress(self, fraction: float, message: str = "") -> None:
        self.report(max(0.0, min(1.0, float(fraction))), message)


def resolve(kinds: Mapping[str, str], kind: str) -> Callable[[JobContext], str]:
    if kind not in kinds:
        raise JobError(f"unknown job kind {kind!r}")
    module, _, attr = kinds[kind].partition(":")
    return getattr(importlib.import_module(module), attr)


# --- worker side (runs in a pool process) ----------------------------------------------

_worker_catalogs: dict[str, Catalog] = {}


def _catalog(url: str) -> Catalog:
    if url not in _worker_catalogs:
        _worker_catalogs[url] = Catalog(url)
    return _worker_catalogs[url]


def run_job(job_id: int, db_url: str, data_root: str, lease_s: float, kinds: dict) -> None:
    """Pool entry point: run one claimed job to its end, renewing its lease meanwhile."""
    catalog = _catalog(db_url)
    with catalog.session() as s:
        job = s.get(Job, job_id)
        kind, session_id = job.kind, job.session_id
        params = json.loads(job.params_json) if job.params_json else {}
    stop = threading.Event()
    beat = threading.Thread(target=_heartbeat, args=(catalog, job_id, lease_s, stop), daemon=True)
    beat.start()
    reporter = _Reporter(catalog, job_id, lease_s)
    ctx = JobContext(job_id, kind, session_id, DataRoot(Path(data_root)), catalog, reporter, params)
    try:
        message = resolve(kinds, kind)(ctx) or "done"
        _finish(catalog, job_id, "done", message, None)
    except Exception as exc:  # the job's own failure: record it, do not retry
        reason = str(exc) or type(exc).__name__
        log.debug("job %d failed:\n%s", job_id, traceback.format_exc())
        _finish(catalog, job_id, "failed", reason, f"{type(exc).__name__}: {reason}")
    finally:
        stop.set()


def _heartbeat(catalog: Catalog, job_id: int, lease_s: float, stop: threading.Event) -> None:
    while not stop.wait(lease_s / 3):
        with catalog.session() as s:
            s.execute(
                update(Job)
                .where(Job.id == job_id, Job.state == "running")
                .values(lease_until=now() + lease_s)
            )


class _Reporter:
    """Writes progress to the catalog, at most twice a second."""

    def __init__(self, catalog: Catalog, job_id: int, lease_s: float) -> None:
        self.catalog, self.job_id, self.lease_s = catalog, job_id, lease_s
        self._last = 0.0

    def __call__(self, fraction: float, message: str) -> None:
        t = now()
        if t - self._last < 0.5 and fraction < 1.0:
            return
        self._last = t
        with self.catalog.session() as s:
            s.execute(
                update(Job)
                .where(Job.id == self.job_id, Job.state == "running")
                .values(progress=fraction, message=message[:500], lease_until=t + self.lease_s)
            )


def _finish(catalog: Catalog, job_id: int, state: str, message: str, error: str | None) -> None:
    with catalog.session() as s:
        values = {"state": state, "message": message[:2000], "error": error, "finished_at": now()}
        if state == "done":
            values["progress"] = 1.0
        s.execute(update(Job).where(Job.id == job_id, Job.state == "running").values(**values))
    log.info("job %d %s: %s", job_id, state, message.splitlines()[0] if message else "")


# --- server side ------------------------------------------------------------------------


class EmbeddedExecutor:
    """Claims queued jobs from the catalog and runs them in a local process pool."""

    def __init__(
        self,
        catalog: Catalog,
        root: DataRoot,
        workers: int = 2,
        lease_s: float = 60.0,
        kinds: Mapping[str, str] | None = None,
        poll_s: float = 1.0,
    ) -> None:
        from server.job_kinds import JOB_KINDS

        self.catalog, self.root = catalog, root
        self.workers, self.lease_s, self.poll_s = workers, lease_s, poll_s
        self.kinds = dict(kinds if kinds is not None else JOB_KINDS)
        self._pool: ProcessPoolExecutor | None = None
        self._inflight: dict[int, Future] = {}
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="jobs", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def wake(self) -> None:
        self._wake.set()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=10)
        if self._pool is not None:
            self._kill_pool(self._pool)
        self._release(list(self._inflight))

    def _new_pool(self) -> ProcessPoolExecutor:
        ctx = multiprocessing.get_context("spawn")
        return ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx)

    @staticmethod
    def _kill_pool(pool: ProcessPoolExecutor) -> None:
        processes = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for p in processes:
            p.terminate()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._reap()
                self._claim_all()
            except Exception:
                log.exception("job dispatcher error")
            self._wake.wait(self.poll_s)
            self._wake.clear()

    def _reap(self) -> None:
        """Jobs whose lease ran out lost their worker: queue them again or give up."""
        t = now()
        with self.catalog.session() as s:
            expired = s.scalars(
                select(Job).where(Job.state == "running", Job.lease_until < t)
            ).all()
            for job in expired:
                if job.id in self._inflight and not self._inflight[job.id].done():
                    continue  # still ours and alive; its heartbeat is late, not lost
                if job.attempts < job.max_attempts:
                    job.state, job.message = "queued", f"worker lost; retry {job.attempts + 1}"
                    log.info("job %d lost its worker; queued again", job.id)
                else:
                    job.state, job.finished_at = "failed", t
                    job.error = job.message = f"worker lost {job.attempts} times (crash?)"
                    log.info("job %d failed: %s", job.id, job.error)

    def _claim_all(self) -> None:
        while len(self._inflight) < self.workers and not self._stop.is_set():
            job_id = self._claim_one()
            if job_id is None:
                return
            self._submit(job_id)

    def _claim_one(self) -> int | None:
        with self.catalog.session() as s:
            job_id = s.scalars(
                select(Job.id).where(Job.state == "queued").order_by(Job.id).limit(1)
            ).first()
            if job_id is None:
                return None
            t = now()
            claimed = s.execute(
                update(Job)
                .where(Job.id == job_id, Job.state == "queued")
                .values(
                    state="running",
                    attempts=Job.attempts + 1,
                    lease_until=t + self.lease_s,
                    started_at=t,
                    message="started",
                )
            ).rowcount
        return job_id if claimed else None

    def _submit(self, job_id: int) -> None:
        if self._pool is None:
            self._pool = self._new_pool()
        args = (job_id, self.catalog.url, str(self.root.root), self.lease_s, self.kinds)
        try:
            future = self._pool.submit(run_job, *args)
        except (BrokenProcessPool, RuntimeError):
            self._pool = self._new_pool()
            future = self._pool.submit(run_job, *args)
        with self._lock:
            self._inflight[job_id] = future
        future.add_done_callback(lambda f, j=job_id: self._done(j, f))

    def _done(self, job_id: int, future: Future) -> None:
        with self._lock:
            self._inflight.pop(job_id, None)
        if future.cancelled() or future.exception() is not None:
            # The worker process died (or the pool was shut down): let the reaper decide.
            log.info("job %d: worker process ended abnormally", job_id)
            if isinstance(future.exception(), BrokenProcessPool):
                self._pool = None
            self._release([job_id])
        self._wake.set()

    def _release(self, job_ids: list[int]) -> None:
        if not job_ids:
            return
        with self.catalog.session() as s:
            s.execute(
                update(Job)
                .where(Job.id.in_(job_ids), Job.state == "running")
                .values(lease_until=0.0)
            )
