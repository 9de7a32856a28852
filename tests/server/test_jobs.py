"""The embedded executor: jobs run in a process pool, report progress, and a job whose
worker died is retried under its lease, up to its attempts."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from server.catalog import Catalog, Job
from server.jobs import EmbeddedExecutor, enqueue
from server.storage import DataRoot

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
    executor = EmbeddedExecutor(catalog, root, workers=2, lease_s=3.0, kinds=KINDS, poll_s=0.2)
    executor.start()
    yield catalog, executor
    executor.stop()
    catalog.dispose()


def _queue(catalog: Catalog, kind: str, max_attempts: int = 3) -> int:
    with catalog.session() as s:
        return enqueue(s, kind, None, max_attempts).id


def _wait_final(catalog: Catalog, job_id: int, timeout_s: float = 180.0) -> Job:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with catalog.session() as s:
            job = s.get(Job, job_id)
            if job.state in ("done", "failed"):
                return job
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} did not finish")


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
