"""Background jobs: an `Executor` interface and the embedded default.

The embedded executor keeps its queue in the catalog's `jobs` table and runs jobs in a
process pool inside the server. A running job holds a lease that its worker renews; a job
whose worker died (crash, server killed) loses the lease and is queued again, up to
`max_attempts`. An exception raised by the job itself fails it at once (it would fail
again). The server's job kinds are listed in `server.job_kinds.JOB_KINDS` (this module
does not import it: the executor is handed its table).

A kind may follow another (`JobKind.follows`): when a job of the followed kind is done for
a verified session, the follow-ups whose needed files (`JobKind.needs`) the session holds
are queued; a follow-up is queued again when such a file arrives later.

A job is cancelled by `cancel_job` (docs/deployment.md, "Cancelling a job"): a queued one
at once; a running one is marked `cancelling`, its lease becoming the time of the request.
Its next progress report raises `JobCancelled` in the job, which unwinds it (its `finally`
blocks clean up) and records it `cancelled`; a worker that has not stopped within the
executor's grace period is killed by it. A cancelled job queues no follow-ups.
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
from sqlalchemy.orm import Session as DbSession

from server.catalog import (
    FINISHED_JOB_STATES,
    Catalog,
    FileRow,
    FileState,
    Job,
    JobState,
    SessionRow,
    SessionState,
    now,
)
from server.pipeline.stage import Progress
from server.storage import DataRoot
from shared.processes import local_pid, process_name

log = logging.getLogger(__name__)


class JobError(RuntimeError):
    """A job cannot do its work; the message is shown to the user."""


class UnknownJob(JobError):
    """No job has that id."""


class JobFinished(JobError):
    """The job has already ended: nothing is left to cancel."""


class JobCancelled(BaseException):  # noqa: N818 (a signal, like KeyboardInterrupt)
    """Raised in a job by `JobContext.progress` once the job is asked to stop.

    A BaseException, as KeyboardInterrupt is: a job's `except Exception` does not turn it
    into a failure, and its `finally` blocks run (an export removes its partial folder)."""


@dataclass(frozen=True)
class JobKind:
    """A job kind: its function, and what it follows.

    `run` is "module:function" (the function takes a `JobContext`, returns a message). A
    follow-up (`follows` set) is queued by the executor, never by hand-written chains."""

    run: str
    follows: str | None = None  # the kind whose success for a session queues this one
    needs: tuple[str, ...] = ()  # file kinds (catalog.FileKind) the session must hold
    # What one job needs of a node, for a cluster executor (server.jobs_ray): CPU cores,
    # GPUs (asked for only where the cluster has any) and memory (0: not declared).
    cpus: float = 1.0
    gpus: float = 0.0
    memory_mb: int = 0
    # "module:function(root: DataRoot, params: dict)", run by the server after a job of
    # this kind was cancelled without its own code unwinding (queued, killed, worker lost):
    # it removes what such a worker leaves behind.
    on_cancel: str | None = None


KindTable = Mapping[str, "str | JobKind"]  # a plain "module:function" is a kind that follows none


def job_kind(kinds: KindTable, name: str) -> JobKind:
    if name not in kinds:
        raise JobError(f"unknown job kind {name!r}")
    entry = kinds[name]
    return entry if isinstance(entry, JobKind) else JobKind(run=entry)


@dataclass(frozen=True)
class JobQueue:
    """How a service queues jobs: the kinds, the attempts each gets (the server's setting
    `job_max_attempts`), and the executor's wake-up."""

    kinds: KindTable
    max_attempts: int = 3
    wake: Callable[[], None] = lambda: None

    def add(self, db: DbSession, kind: str, session_id: str | None, **params: Any) -> Job:
        return enqueue(db, kind, session_id, self.max_attempts, params or None)

    def cancel(self, catalog: Catalog, root: DataRoot, job_id: int) -> None:
        cancel_job(catalog, root, self.kinds, job_id)
        self.wake()


class Executor(Protocol):
    def start(self) -> None: ...
    def stop(self) -> None: ...
    def wake(self) -> None:
        """A job was queued: look at the queue now."""


def enqueue(
    db: DbSession,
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
    existing = db.scalars(
        select(Job).where(
            Job.kind == kind,
            Job.session_id == session_id,
            Job.state == JobState.QUEUED,
            Job.params_json == params_json if params_json else Job.params_json.is_(None),
        )
    ).first()
    if existing is not None:
        return existing
    job = Job(
        kind=kind,
        session_id=session_id,
        max_attempts=max_attempts,
        message=JobState.QUEUED,
        params_json=params_json,
    )
    db.add(job)
    db.flush()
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
    report: Progress
    params: dict[str, Any] = field(default_factory=dict)

    def progress(self, fraction: float, message: str = "") -> None:
        self.report(max(0.0, min(1.0, float(fraction))), message)


def resolve(kinds: KindTable, kind: str) -> Callable[[JobContext], str]:
    return _function(job_kind(kinds, kind).run)


def _function(name: str) -> Callable:
    module, _, attr = name.partition(":")
    return getattr(importlib.import_module(module), attr)


def cancel_job(catalog: Catalog, root: DataRoot, kinds: KindTable, job_id: int) -> str:
    """Cancel a job: a queued one at once, a running one soon (its next progress report stops
    it; its executor kills it after its grace period). Returns the new state.

    Raises UnknownJob, or JobFinished for a job that has already ended. Asking again while
    it is `cancelling` changes nothing."""
    for _ in range(3):  # a queued job may be claimed between the read and the write
        with catalog.session() as db:
            job = db.get(Job, job_id)
            if job is None:
                raise UnknownJob(f"no job {job_id}")
            state = JobState(job.state)
            if state in FINISHED_JOB_STATES:
                raise JobFinished(f"job {job_id} has already ended: {state}")
            if state == JobState.CANCELLING:
                return state
            t = now()
            if state == JobState.QUEUED:
                values = {"state": JobState.CANCELLED, "finished_at": t,
                          "message": "cancelled before it started"}  # fmt: skip
            else:
                values = {"state": JobState.CANCELLING, "lease_until": t,
                          "message": "cancelling"}  # fmt: skip
            guard = (Job.id == job_id) & (Job.state == state)
            changed = db.execute(update(Job).where(guard).values(**values)).rowcount
            kind, params = job.kind, json.loads(job.params_json) if job.params_json else {}
        if changed:
            log.info("job %d %s by request", job_id, values["state"])
            if values["state"] == JobState.CANCELLED:
                run_cancel_hook(kinds, root, job_id, kind, params)
            return values["state"]
    raise JobError(f"job {job_id} changed state while being cancelled; ask again")


def run_cancel_hook(
    kinds: KindTable, root: DataRoot, job_id: int, kind: str, params: dict[str, Any]
) -> None:
    """The kind's `on_cancel`, for a job whose own code did not unwind; never raises."""
    try:
        hook = job_kind(kinds, kind).on_cancel
        if hook:
            _function(hook)(root, params)
    except Exception:
        log.exception("job %d: the clean-up after its cancel failed", job_id)


def queue_followers(
    db: DbSession,
    kinds: KindTable,
    session_id: str,
    max_attempts: int,
    finished: str | None = None,
    arrived: str | None = None,
) -> list[Job]:
    """Queue the follow-ups that are now due for a session: those of the kind `finished`
    (a job of it just succeeded), or those needing the file kind `arrived` (one was just
    accepted) whose followed kind has already succeeded. Only for verified sessions.

    Call it after the write that triggers it, in the same transaction: SQLite then orders
    it against the other trigger, and on PostgreSQL the session row's lock does, so a file
    that arrives while the followed job finishes is seen by one of the two."""
    row = db.get(SessionRow, session_id, populate_existing=True, with_for_update=True)
    if row is None or row.status != SessionState.VERIFIED:
        return []
    held = set(
        db.scalars(
            select(FileRow.kind).where(
                FileRow.session_id == session_id, FileRow.state == FileState.ACCEPTED
            )
        )
    )
    queued = []
    for name in kinds:
        kind = job_kind(kinds, name)
        if kind.follows is None or not set(kind.needs) <= held:
            continue
        if finished is not None and kind.follows != finished:
            continue
        if arrived is not None and (
            arrived not in kind.needs or not _succeeded(db, kind.follows, session_id)
        ):
            continue
        queued.append(enqueue(db, name, session_id, max_attempts))
    return queued


def _succeeded(db: DbSession, kind: str, session_id: str) -> bool:
    done = select(Job.id).where(
        Job.kind == kind, Job.session_id == session_id, Job.state == JobState.DONE
    )
    return db.scalars(done.limit(1)).first() is not None


# --- worker side (runs in a pool process) ----------------------------------------------

_worker_catalogs: dict[str, Catalog] = {}


def _catalog(url: str) -> Catalog:
    if url not in _worker_catalogs:
        _worker_catalogs[url] = Catalog(url)
    return _worker_catalogs[url]


def work_on_job(job_id: int, db_url: str, data_root: str, lease_s: float, kinds: dict) -> None:
    """Pool entry point: run one claimed job to its end, renewing its lease meanwhile."""
    catalog = _catalog(db_url)
    with catalog.session() as db:
        job = db.get(Job, job_id)
        kind, session_id, state = job.kind, job.session_id, job.state
        params = json.loads(job.params_json) if job.params_json else {}
        job.worker = process_name()
    if state == JobState.CANCELLING:  # cancelled between its claim and its start
        _finish(catalog, job_id, JobState.CANCELLED, "cancelled before it started", None)
        return
    stop = threading.Event()
    beat = threading.Thread(target=_heartbeat, args=(catalog, job_id, lease_s, stop), daemon=True)
    beat.start()
    reporter = _Reporter(catalog, job_id, lease_s)
    ctx = JobContext(job_id, kind, session_id, DataRoot(Path(data_root)), catalog, reporter, params)
    try:
        message = resolve(kinds, kind)(ctx) or "done"
        _finish(catalog, job_id, JobState.DONE, message, None, kinds)
    except JobCancelled as exc:
        _finish(catalog, job_id, JobState.CANCELLED, str(exc) or "cancelled", None)
    except Exception as exc:  # the job's own failure: record it, do not retry
        reason = str(exc) or type(exc).__name__
        log.debug("job %d failed:\n%s", job_id, traceback.format_exc())
        _finish(catalog, job_id, JobState.FAILED, reason, f"{type(exc).__name__}: {reason}")
    finally:
        stop.set()


def _heartbeat(catalog: Catalog, job_id: int, lease_s: float, stop: threading.Event) -> None:
    while not stop.wait(lease_s / 3):
        with catalog.session() as db:
            db.execute(
                update(Job)
                .where(Job.id == job_id, Job.state == JobState.RUNNING)
                .values(lease_until=now() + lease_s)
            )


class _Reporter:
    """Writes progress to the catalog, at most twice a second, and raises `JobCancelled`
    once the job is `cancelling`. A report of 1.0 (the job is complete; an export sends it
    after its rename) never raises: the job then ends `done`."""

    def __init__(self, catalog: Catalog, job_id: int, lease_s: float) -> None:
        self.catalog, self.job_id, self.lease_s = catalog, job_id, lease_s
        self._last = 0.0
        self._cancelled = False

    def __call__(self, fraction: float, message: str) -> None:
        if self._cancelled and fraction < 1.0:
            raise JobCancelled("cancelled by request")
        t = now()
        if t - self._last < 0.5 and fraction < 1.0:
            return
        self._last = t
        with self.catalog.session() as db:
            written = db.execute(
                update(Job)
                .where(Job.id == self.job_id, Job.state == JobState.RUNNING)
                .values(progress=fraction, message=message[:500], lease_until=t + self.lease_s)
            ).rowcount
            if not written:
                state = db.scalar(select(Job.state).where(Job.id == self.job_id))
                self._cancelled = state in (JobState.CANCELLING, JobState.CANCELLED)
        if self._cancelled and fraction < 1.0:
            raise JobCancelled("cancelled by request")


def _finish(
    catalog: Catalog,
    job_id: int,
    state: JobState,
    message: str,
    error: str | None,
    kinds: KindTable | None = None,
) -> None:
    """Record the job's end; a success queues its follow-ups in the same transaction, unless
    the job was asked to stop meanwhile (it is then `done`, and followed by nothing)."""
    with catalog.session() as db:
        values = {"state": state, "message": message[:2000], "error": error, "finished_at": now()}
        if state == JobState.DONE:
            values["progress"] = 1.0
        running = (Job.id == job_id) & (Job.state == JobState.RUNNING)
        ended = db.execute(update(Job).where(running).values(**values)).rowcount
        if not ended:  # asked to stop: it stopped, failed, or finished before it could
            if state == JobState.DONE:
                values["message"] = f"{message} (finished before the cancel took effect)"[:2000]
            cancelling = (Job.id == job_id) & (Job.state == JobState.CANCELLING)
            db.execute(update(Job).where(cancelling).values(**values))
        job = db.get(Job, job_id)
        if ended and state == JobState.DONE and kinds is not None and job.session_id:
            queue_followers(db, kinds, job.session_id, job.max_attempts, finished=job.kind)
    log.info("job %d %s: %s", job_id, state, message.splitlines()[0] if message else "")


# --- server side ------------------------------------------------------------------------


def claim_next(catalog: Catalog, lease_s: float) -> int | None:
    """Claim the oldest queued job for this process; its id, or None when none is queued.

    Several server processes may share one catalog. On PostgreSQL the candidate row is
    locked (`FOR UPDATE SKIP LOCKED`), so concurrent claimers take different jobs without
    waiting on each other; SQLite has no row locks and serialises the claim's write
    transaction instead. Either way the update is guarded by the queued state, so a job is
    claimed once."""
    with catalog.session() as db:
        pick = select(Job.id).where(Job.state == JobState.QUEUED).order_by(Job.id).limit(1)
        if db.get_bind().dialect.name == "postgresql":
            pick = pick.with_for_update(skip_locked=True)
        job_id = db.scalars(pick).first()
        if job_id is None:
            return None
        t = now()
        claimed = db.execute(
            update(Job)
            .where(Job.id == job_id, Job.state == JobState.QUEUED)
            .values(
                state=JobState.RUNNING,
                attempts=Job.attempts + 1,
                lease_until=t + lease_s,
                started_at=t,
                message="started",
            )
        ).rowcount
    return job_id if claimed else None


class EmbeddedExecutor:
    """Claims queued jobs from the catalog and runs them in a local process pool."""

    def __init__(
        self,
        catalog: Catalog,
        root: DataRoot,
        kinds: KindTable,
        workers: int = 2,
        lease_s: float = 60.0,
        poll_s: float = 1.0,
        cancel_grace_s: float = 30.0,
    ) -> None:
        self.catalog, self.root = catalog, root
        self.workers, self.lease_s, self.poll_s = workers, lease_s, poll_s
        self.cancel_grace_s = cancel_grace_s
        self.kinds = dict(kinds)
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
        with self._lock:
            pool, self._pool = self._pool, None
            inflight = list(self._inflight)
        if pool is not None:
            self._kill_pool(pool)
        self._release(inflight)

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
                self._enforce_cancels()
                self._claim_all()
            except Exception:
                log.exception("job dispatcher error")
            self._wake.wait(self.poll_s)
            self._wake.clear()

    def _reap(self) -> None:
        """Jobs whose lease ran out lost their worker: queue them again or give up.

        Each change is guarded by the state and lease it was judged on, so a worker that
        finishes meanwhile keeps its result."""
        t = now()
        with self.catalog.session() as db:
            expired = db.scalars(
                select(Job).where(Job.state == JobState.RUNNING, Job.lease_until < t)
            ).all()
            for job in expired:
                with self._lock:
                    future = self._inflight.get(job.id)
                if future is not None and not future.done():
                    continue  # still ours and alive; its heartbeat is late, not lost
                if job.attempts < job.max_attempts:
                    values = {
                        "state": JobState.QUEUED,
                        "message": f"worker lost; retry {job.attempts + 1}",
                    }
                else:
                    reason = f"worker lost {job.attempts} times (crash?)"
                    values = {
                        "state": JobState.FAILED,
                        "finished_at": t,
                        "error": reason,
                        "message": reason,
                    }
                still_lost = (
                    (Job.id == job.id)
                    & (Job.state == JobState.RUNNING)
                    & (Job.lease_until == job.lease_until)
                )
                if db.execute(update(Job).where(still_lost).values(**values)).rowcount:
                    log.info("job %d lost its worker: %s", job.id, values["message"])

    def _enforce_cancels(self) -> None:
        """Stop the workers of cancelled jobs that did not stop within the grace period (a
        `cancelling` job's lease is the time of the request), and end the cancel of a job
        whose executor is gone (a lease past that)."""
        overdue = now() - self.cancel_grace_s  # asked before this: past the grace period
        with self._lock:
            ours = {j for j, f in self._inflight.items() if not f.done()}
        with self.catalog.session() as db:
            cancelling = Job.state == JobState.CANCELLING
            if ours:  # also those another server ended while our worker still runs them
                cancelling |= Job.id.in_(ours) & (Job.state == JobState.CANCELLED)
            rows = db.execute(
                select(Job.id, Job.state, Job.lease_until, Job.worker).where(cancelling)
            ).all()
        for job_id, state, asked, worker in rows:
            asked = asked or 0.0
            if job_id in ours:
                if state == JobState.CANCELLED or asked < overdue:
                    self._stop_worker(job_id, worker)
                elif worker is None:
                    self._cancel_unstarted(job_id)
            elif asked + self.lease_s < overdue:
                self._settle_cancelled(job_id, "cancelled (the server running it was lost)")

    def _stop_worker(self, job_id: int, worker: str | None) -> None:
        """Kill the pool process running a cancelled job, and with it the pool (a process
        pool does not survive the loss of one of its processes): the jobs of its other
        processes are queued again without counting an attempt. Done here, not left to the
        pool's own breakage handling, so the order is known: every process of the pool is
        gone before its jobs are settled and queued again."""
        pid = local_pid(worker or "")
        with self._lock:
            pool = self._pool
            procs = dict(getattr(pool, "_processes", None) or {})
            if pid not in procs:
                return
            self._pool = None  # the next submit starts a new one
            others = [j for j in self._inflight if j != job_id]
            for j in [job_id, *others]:
                self._inflight.pop(j, None)  # their futures' ends are handled here
        log.info("job %d: killing its worker %s (cancelled, no progress report)", job_id, pid)
        for proc_pid, proc in procs.items():
            if proc_pid == pid:
                proc.kill()
            else:
                proc.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs.values():
            proc.join(10)  # reaped: the kind's clean-up sees them gone
        self._settle_cancelled(
            job_id,
            f"cancelled: its worker was killed, {self.cancel_grace_s:g} s after the request "
            "without a progress report",
        )
        for j in others:
            self._requeue(j)  # a running one; one being cancelled too is now cancelled
            self._settle_cancelled(j, "cancelled (its worker stopped)")
        self._wake.set()

    def _cancel_unstarted(self, job_id: int) -> None:
        """A cancelled job handed to a worker that has not started it (a pool starts at
        once; a cluster executor may drop it)."""

    def _settle_cancelled(self, job_id: int, message: str) -> None:
        """A cancelling job whose worker is gone is cancelled, once its kind has cleaned up
        (so a job seen `cancelled` has left nothing behind)."""
        with self.catalog.session() as db:
            job = db.get(Job, job_id)
            if job is None or job.state != JobState.CANCELLING:
                return
            kind, params = job.kind, json.loads(job.params_json) if job.params_json else {}
        run_cancel_hook(self.kinds, self.root, job_id, kind, params)
        with self.catalog.session() as db:
            guard = (Job.id == job_id) & (Job.state == JobState.CANCELLING)
            values = {"state": JobState.CANCELLED, "finished_at": now(), "message": message}
            if db.execute(update(Job).where(guard).values(**values)).rowcount:
                log.info("job %d cancelled: %s", job_id, message)

    def _claim_all(self) -> None:
        while self._busy() < self.workers and not self._stop.is_set():
            job_id = self._claim_one()
            if job_id is None:
                return
            log.info("job %d claimed", job_id)
            try:
                self._submit(job_id)
            except Exception:
                log.exception("job %d could not be started", job_id)
                self._release([job_id])  # the reaper queues it again at once

    def _busy(self) -> int:
        with self._lock:
            return len(self._inflight)

    def _claim_one(self) -> int | None:
        return claim_next(self.catalog, self.lease_s)

    def _submit(self, job_id: int) -> None:
        """Hand a claimed job to the pool. The pool is swapped under the lock, also by
        `_done` on the pool's callback thread, so this never submits to a discarded pool."""
        args = (job_id, self.catalog.url, str(self.root.root), self.lease_s, self.kinds)
        with self._lock:
            try:
                future = self._live_pool().submit(work_on_job, *args)
            except (BrokenProcessPool, RuntimeError):
                self._pool = self._new_pool()
                future = self._pool.submit(work_on_job, *args)
            self._inflight[job_id] = future
        future.add_done_callback(lambda f, j=job_id: self._done(j, f))

    def _live_pool(self) -> ProcessPoolExecutor:
        """The pool to submit to (called with the lock held)."""
        if self._pool is None:
            self._pool = self._new_pool()
        return self._pool

    def _done(self, job_id: int, future: Future) -> None:
        """Runs on the pool's callback thread."""
        broken = not future.cancelled() and isinstance(future.exception(), BrokenProcessPool)
        with self._lock:
            if self._inflight.get(job_id) is not future:
                return  # handled by `_stop_worker`
            self._inflight.pop(job_id)
            if broken and self._pool is not None and not self._pool_alive(self._pool):
                self._pool = None  # the next submit starts a new one
        if future.cancelled() or future.exception() is not None:
            # The worker process died (or the pool was shut down): let the reaper decide.
            log.info("job %d: worker process ended abnormally", job_id)
            self._release([job_id])
            self._settle_cancelled(job_id, self._ended_message(job_id))
        self._wake.set()

    def _ended_message(self, job_id: int) -> str:
        return "cancelled (its worker stopped)"

    def _requeue(self, job_id: int) -> None:
        """Queue again a job stopped only because a cancelled one shared its pool."""
        with self.catalog.session() as db:
            db.execute(
                update(Job)
                .where(Job.id == job_id, Job.state == JobState.RUNNING)
                .values(
                    state=JobState.QUEUED,
                    attempts=Job.attempts - 1,
                    message="queued again: its worker pool stopped for a cancelled job",
                )
            )

    @staticmethod
    def _pool_alive(pool: ProcessPoolExecutor) -> bool:
        return not getattr(pool, "_broken", False)

    def _release(self, job_ids: list[int]) -> None:
        if not job_ids:
            return
        with self.catalog.session() as db:
            db.execute(
                update(Job)
                .where(Job.id.in_(job_ids), Job.state == JobState.RUNNING)
                .values(lease_until=0.0)
            )
