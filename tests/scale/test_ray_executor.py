"""The Ray executor on a local Ray instance: jobs run as Ray tasks with the embedded
executor's progress, failure and retry semantics, and a server configured for Ray ingests
an uploaded session there."""

from __future__ import annotations

import os
import time

import httpx
import pytest

from device.uploader import upload_pending
from server.catalog import Catalog, Job
from server.jobs import JobKind, enqueue
from server.storage import DataRoot
from shared.manifest import read_manifest
from synth.live import make_session, mint_token, start_server

KINDS = {
    "where": "rayhelpers:where",
    "fails": "rayhelpers:fails",
    "crash_once": "rayhelpers:crash_once",
    "train_like": JobKind("rayhelpers:where", cpus=2, gpus=1, memory_mb=256),
}


@pytest.fixture()
def ray_executor(ray_cluster, tmp_path):
    from server.jobs_ray import RayExecutor

    catalog = Catalog(f"sqlite:///{tmp_path / 'catalog.sqlite'}")
    catalog.migrate()
    executor = RayExecutor(catalog, DataRoot(tmp_path).init(), KINDS, lease_s=5.0, poll_s=0.2)
    executor.start()
    yield catalog, executor
    executor.stop()
    catalog.dispose()


def _wait_final(catalog: Catalog, job_id: int, timeout_s: float = 120.0) -> Job:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with catalog.session() as s:
            job = s.get(Job, job_id)
            if job.state in ("done", "failed"):
                return job
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} did not finish")


def _until(predicate, timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if value := predicate():
            return value
        time.sleep(0.3)
    raise AssertionError("timed out")


def _queue(catalog: Catalog, kind: str) -> int:
    with catalog.session() as s:
        return enqueue(s, kind, None).id


def test_jobs_run_as_ray_tasks_fail_and_retry(ray_executor):
    catalog, executor = ray_executor
    assert executor.workers == 2  # the cluster's CPUs
    where = _wait_final(catalog, _queue(catalog, "where"))
    assert where.state == "done" and where.progress == 1.0 and where.attempts == 1
    assert where.message.startswith("ray task ") and f"pid {os.getpid()}" not in where.message
    fails = _wait_final(catalog, _queue(catalog, "fails"))
    assert (fails.state, fails.attempts, fails.error) == ("failed", 1, "ValueError: bad input")
    crash = _wait_final(catalog, _queue(catalog, "crash_once"))  # the Ray worker dies once
    assert (crash.state, crash.message, crash.attempts) == ("done", "survived", 2)


def test_declared_resources_become_task_options(ray_executor):
    _, executor = ray_executor
    assert executor.task_options("where") == {"num_cpus": 1.0, "name": "vitamin-where"}
    # no GPU on this cluster: a GPU kind still runs, on CPUs, with its memory declared
    assert executor.task_options("train_like") == {
        "num_cpus": 2, "name": "vitamin-train_like", "memory": 256 << 20}  # fmt: skip


def test_server_on_ray_ingests_an_uploaded_session(ray_cluster, tmp_path):
    root = tmp_path / "server-data"
    user, device = mint_token(root, "user", "alice"), mint_token(root, "device", "pi-test")
    env = {"VITAMIN_EXECUTOR": "ray", "VITAMIN_RAY_ADDRESS": ray_cluster,
           "VITAMIN_MIN_FREE_BYTES": "0"}  # fmt: skip
    log = tmp_path / "server.log"
    srv = start_server(root, env=env, log_path=log)
    try:
        session = make_session(tmp_path / "pi", segments=2, frames=10)
        sid = read_manifest(session).session_id
        assert not upload_pending(tmp_path / "pi", srv.url, device).errors
        catalog = Catalog(f"sqlite:///{root.resolve() / 'catalog.sqlite'}")

        def ingest_ended() -> Job | None:
            with catalog.session() as s:
                job = s.query(Job).filter_by(kind="ingest", session_id=sid).first()
            return job if job is not None and job.state in ("done", "failed") else None

        ingest = _until(ingest_ended, 120)
        catalog.dispose()
        assert (ingest.state, ingest.attempts) == ("done", 1), ingest.error
        r = httpx.get(f"{srv.url}/api/v1/sessions/{sid}",
                      headers={"Authorization": f"Bearer {user}"})  # fmt: skip
        assert r.json()["status"] == "verified"
    finally:
        srv.stop()
    assert "ray executor: 2 jobs in flight" in log.read_text()
