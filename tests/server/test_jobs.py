"""The embedded executor: jobs run in a process pool, report progress, and a job whose
worker died is retried under its lease, up to its attempts; a cancelled job stops, and
queues nothing after it."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from sqlalchemy import select

from server.catalog import Catalog, FileKind, FileRow, FileState, Job, SessionRow, SessionState
from server.jobs import (
    EmbeddedExecutor,
    JobFinished,
    JobKind,
    UnknownJob,
    cancel_job,
    enqueue,
    queue_followers,
)
from server.storage import DataRoot
from synth.job_gates import GATES as GATE_KINDS
from synth.waiting import wait_until

HELPERS = Path(__file__).resolve().parent
KINDS = {
    "steps": "jobhelpers:steps",
    "fails": "jobhelpers:fails",
    "crash_once": "jobhelpers:crash_once",
    "always_crash": "jobhelpers:always_crash",
}


@pytest.fixture()
def setup(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(HELPERS))  # spawned workers inherit sys.path
    root = DataRoot(tmp_path).init()
    catalog = Catalog(f"sqlite:///{tmp_path / 'catalog.sqlite'}")
    catalog.migrate()
    executor = EmbeddedExecutor(catalog, root, KINDS, workers=2, lease_s=3.0, poll_s=0.2)
    executor.start()
    yield catalog, executor
    executor.stop()
    catalog.dispose()


def _queue(catalog: Catalog, kind: str, max_attempts: int = 3) -> int:
    with catalog.session() as s:
        return enqueue(s, kind, None, max_attempts).id


def _wait_final(catalog: Catalog, job_id: int, timeout_s: float = 180.0) -> Job:
    def final() -> Job | None:
        with catalog.session() as s:
            job = s.get(Job, job_id)
            return job if job.state in ("done", "failed", "cancelled") else None

    return wait_until(final, f"job {job_id} to finish", timeout_s, every_s=0.2)


def test_job_runs_and_reports(setup):
    catalog, executor = setup
    job = _wait_final(catalog, _queue(catalog, "steps"))
    assert (job.state, job.progress, job.message, job.attempts) == (
        "done",
        1.0,
        "all steps done",
        1,
    )


def test_failing_job_fails_once_with_its_reason(setup):
    catalog, executor = setup
    job = _wait_final(catalog, _queue(catalog, "fails"))
    assert job.state == "failed" and job.attempts == 1
    assert "retry cannot fix" in job.message and job.error.startswith("ValueError")


def test_crashed_worker_is_retried(setup):
    catalog, executor = setup
    job = _wait_final(catalog, _queue(catalog, "crash_once"))
    assert (job.state, job.message, job.attempts) == ("done", "survived", 2)
    # the pool came back: later jobs still run
    assert _wait_final(catalog, _queue(catalog, "steps")).state == "done"


def test_job_that_always_crashes_gives_up(setup):
    catalog, executor = setup
    job = _wait_final(catalog, _queue(catalog, "always_crash", max_attempts=2))
    assert job.state == "failed" and job.attempts == 2 and "worker lost" in job.error


def test_job_left_running_by_a_dead_server_is_taken_over(setup):
    catalog, executor = setup
    with catalog.session() as s:
        orphan = Job(kind="steps", state="running", attempts=1, lease_until=time.time() - 1)
        s.add(orphan)
        s.flush()
        job_id = orphan.id
    executor.wake()
    job = _wait_final(catalog, job_id)
    assert (job.state, job.attempts) == ("done", 2)


def test_same_job_is_not_queued_twice(setup):
    catalog, _ = setup
    with catalog.session() as s:
        a = enqueue(s, "steps", "sess-1")
        b = enqueue(s, "steps", "sess-1")
        assert a.id == b.id


CHAIN = {
    "first": "jobhelpers:steps",
    "then": JobKind("jobhelpers:steps", follows="first"),
    "with_video": JobKind("jobhelpers:steps", follows="first", needs=(FileKind.GOPRO,)),
}


def _catalog_with(tmp_path, sessions: dict[str, SessionState]) -> Catalog:
    """A migrated SQLite catalog holding these sessions in these states."""
    catalog = Catalog(f"sqlite:///{tmp_path / 'catalog.sqlite'}")
    catalog.migrate()
    with catalog.session() as db:
        for sid, status in sessions.items():
            db.add(SessionRow(id=sid, device_id="pi", started_at="2026-12-15T10:00:00Z"))
            db.flush()
            db.get(SessionRow, sid).status = status
    return catalog


@pytest.fixture()
def chain(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(HELPERS))
    root = DataRoot(tmp_path).init()
    catalog = _catalog_with(tmp_path, {"s-verified": SessionState.VERIFIED,
                                       "s-bad": SessionState.INVALID})  # fmt: skip
    executor = EmbeddedExecutor(catalog, root, CHAIN, workers=1, lease_s=3.0, poll_s=0.2)
    executor.start()
    yield catalog, executor
    executor.stop()
    catalog.dispose()


def _jobs_of(catalog: Catalog, session_id: str) -> dict[str, Job]:
    with catalog.session() as db:
        return {j.kind: j for j in db.scalars(select(Job).where(Job.session_id == session_id))}


def test_a_kind_that_follows_is_queued_when_its_leader_succeeds(chain):
    catalog, executor = chain
    with catalog.session() as db:
        first = enqueue(db, "first", "s-verified", max_attempts=5).id
        enqueue(db, "first", "s-bad")
    executor.wake()
    assert _wait_final(catalog, first).state == "done"
    deadline = time.monotonic() + 60
    while "then" not in _jobs_of(catalog, "s-verified") and time.monotonic() < deadline:
        time.sleep(0.1)
    jobs = _jobs_of(catalog, "s-verified")
    assert _wait_final(catalog, jobs["then"].id).state == "done"
    assert jobs["then"].max_attempts == 5  # the leader's attempts, i.e. the server's setting
    assert "with_video" not in jobs  # needs a GoPro file the session does not hold
    _wait_final(catalog, _jobs_of(catalog, "s-bad")["first"].id)
    assert set(_jobs_of(catalog, "s-bad")) == {"first"}  # not verified: nothing follows

    with catalog.session() as db:  # a GoPro file arrives later: what needs it is queued now
        db.add(
            FileRow(session_id="s-verified", kind=FileKind.GOPRO, name="GX010001.MP4",
                    bytes=1, state=FileState.ACCEPTED)
        )  # fmt: skip
        db.flush()
        queued = queue_followers(db, CHAIN, "s-verified", 4, arrived=FileKind.GOPRO)
        assert [j.kind for j in queued] == ["with_video"] and queued[0].max_attempts == 4


def test_the_kind_table_has_no_import_cycle():
    """server.jobs is importable without server.job_kinds, which names the functions."""
    import subprocess
    import sys

    code = "import server.jobs, sys; assert 'server.job_kinds' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


GATES = {k: GATE_KINDS[k] for k in ("hold", "stuck", "finish_anyway")}
GATES["then"] = JobKind("jobhelpers:steps", follows="finish_anyway")
GATES["then_hold"] = JobKind("jobhelpers:steps", follows="hold")


@pytest.fixture()
def gated(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(HELPERS))
    root = DataRoot(tmp_path).init()
    catalog = _catalog_with(tmp_path, {"s-1": SessionState.VERIFIED})
    executor = EmbeddedExecutor(catalog, root, GATES, workers=2, lease_s=3.0, poll_s=0.2,
                                cancel_grace_s=1.0)  # fmt: skip
    executor.start()
    yield catalog, root, executor
    executor.stop()
    catalog.dispose()


def _job(catalog: Catalog, job_id: int) -> Job:
    with catalog.session() as s:
        job = s.get(Job, job_id)
        s.expunge(job)
        return job


def test_killing_a_cancelled_job_does_not_cost_its_neighbour_an_attempt(gated):
    catalog, root, executor = gated
    held, stuck = _queue(catalog, "hold"), _queue(catalog, "stuck")
    first = wait_until(lambda: _job(catalog, held).worker, "the held job to start")
    wait_until(lambda: _job(catalog, stuck).worker, "the stuck job to start")
    assert cancel_job(catalog, root, GATES, stuck) == "cancelling"
    job = wait_until(lambda: (j := _job(catalog, stuck)).state == "cancelled" and j, "the kill")
    assert "its worker was killed" in job.message
    # the pool went down with the killed worker: the other job runs again, same attempt
    again = wait_until(lambda: (j := _job(catalog, held)).worker not in (None, first) and j,
                   "the held job to start again")  # fmt: skip
    assert again.state == "running" and again.attempts == 1
    cancel_job(catalog, root, GATES, held)
    assert _wait_final(catalog, held).state == "cancelled"


def test_a_cancelled_job_queues_no_follow_ups(gated):
    catalog, root, executor = gated
    with catalog.session() as db:
        hold = enqueue(db, "hold", "s-1").id
        late = enqueue(db, "finish_anyway", "s-1").id
    executor.wake()
    for job_id in (hold, late):
        wait_until(lambda j=job_id: _job(catalog, j).worker, f"job {job_id} to start")
        cancel_job(catalog, root, GATES, job_id)
    assert _wait_final(catalog, hold).state == "cancelled"
    done = _wait_final(catalog, late)  # it finished before it could be stopped
    assert (done.state, done.message) == ("done", "finished anyway (finished before the "
                                          "cancel took effect)")  # fmt: skip
    assert set(_jobs_of(catalog, "s-1")) == {"hold", "finish_anyway"}  # no follow-ups
    with pytest.raises(JobFinished, match="already ended: done"):
        cancel_job(catalog, root, GATES, late)
    with pytest.raises(UnknownJob):
        cancel_job(catalog, root, GATES, 999)
