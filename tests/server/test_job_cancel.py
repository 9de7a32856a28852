"""Cancelling jobs on the real server: a queued job at once, a running one at its next
progress report, one that does not report by a kill of its worker; the API's and the
CLI's answers for jobs that are unknown or have ended; on SQLite and on PostgreSQL. The job
kinds are synth.job_gates' (each waits for the test's cancel, so no assertion depends on
timing)."""

from __future__ import annotations

import os

import pytest
from typer.testing import CliRunner

from server.catalog import Catalog
from server.cli import app
from server.config import ServerSettings
from server.jobs import enqueue

from .conftest import CATALOGS, server_on

GRACE_S = 2  # a cancelled job that does not report is killed after this


@pytest.fixture(scope="module", params=CATALOGS)
def srv(request, tmp_path_factory):
    """The server with the gate kinds, on an SQLite catalog and on a PostgreSQL one."""
    env = {"VITAMIN_JOB_WORKERS": "1", "VITAMIN_JOB_CANCEL_GRACE_S": str(GRACE_S)}
    tmp = tmp_path_factory.mktemp("cancel")
    with server_on(request.param, tmp, request, env=env, module="synth.job_gates") as live:
        yield live


def queue(live, kind: str, **params) -> int:
    catalog = Catalog(ServerSettings(data=live.data_root).resolved_database_url())
    try:
        with catalog.session() as s:
            return enqueue(s, kind, None, params=params or None).id
    finally:
        catalog.dispose()


def wait_state(live, client, job_id: int, *states: str) -> dict:
    def reached():
        job = client.get(f"/api/v1/jobs/{job_id}").json()
        return job if job["state"] in states else None

    return live.wait_for(reached, timeout_s=120, what=f"job {job_id} {'/'.join(states)}")


def started(live, job_id: int, what: str = "started") -> bool:
    return (live.data_root / "gates" / f"{job_id}.{what}").exists()


def pid_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_queued_and_running_jobs_are_cancelled(srv):
    with srv.client(srv.user_token) as c:
        running = queue(srv, "hold")
        srv.wait_for(lambda: started(srv, running), what="the first job to start")
        waiting = queue(srv, "hold")  # the only worker is held: this one stays queued
        assert c.get(f"/api/v1/jobs/{waiting}").json()["state"] == "queued"

        r = c.post(f"/api/v1/jobs/{waiting}/cancel")
        assert r.status_code == 202, r.text
        assert (r.json()["state"], r.json()["message"]) == (
            "cancelled",
            "cancelled before it started",
        )
        again = c.post(f"/api/v1/jobs/{waiting}/cancel")
        assert again.status_code == 409 and "already ended: cancelled" in again.json()["detail"]
        assert c.post("/api/v1/jobs/999999/cancel").status_code == 404
        # past PostgreSQL's INTEGER: a 422 on both catalogs, never a database error
        assert c.get(f"/api/v1/jobs/{2**31 - 1}").status_code == 404
        assert c.get(f"/api/v1/jobs/{2**31}").status_code == 422
        with srv.client(srv.device_token) as device:
            assert device.post(f"/api/v1/jobs/{running}/cancel").status_code == 403

        r = c.post(f"/api/v1/jobs/{running}/cancel")
        assert r.status_code == 202 and r.json()["state"] in ("cancelling", "cancelled")
        job = wait_state(srv, c, running, "cancelled", "done", "failed")
        assert (job["state"], job["message"]) == ("cancelled", "cancelled by request")
        assert not started(srv, waiting)  # the cancelled queued job never ran

        after = queue(srv, "steps")  # the worker is free again
        assert wait_state(srv, c, after, "done", "failed")["state"] == "done"


def test_cli_cancels_and_a_job_that_does_not_report_is_killed(srv):
    data = ["--data", str(srv.data_root)]
    runner = CliRunner()
    with srv.client(srv.user_token) as c:
        stuck = queue(srv, "stuck")
        srv.wait_for(lambda: started(srv, stuck), what="the stuck job to start")
        worker = c.get(f"/api/v1/jobs/{stuck}").json()["worker"]
        result = runner.invoke(app, ["job", "cancel", str(stuck), *data])
        assert result.exit_code == 0, result.output
        assert result.output.strip() == f"job {stuck} cancelling"
        listing = runner.invoke(app, ["job", "list", *data])
        assert f"{stuck}  stuck     cancelling" in listing.output

        job = wait_state(srv, c, stuck, "cancelled", "done", "failed")
        assert job["state"] == "cancelled" and "its worker was killed" in job["message"]
        pid = int(worker.rpartition(":")[2])
        srv.wait_for(lambda: pid_gone(pid), what=f"worker {pid} to end")

        ended = runner.invoke(app, ["job", "cancel", str(stuck), *data])
        assert ended.exit_code == 1 and "already ended: cancelled" in ended.output
        unknown = runner.invoke(app, ["job", "cancel", "999999", *data])
        assert unknown.exit_code == 1 and "no job 999999" in unknown.output

        after = queue(srv, "steps")  # a new pool replaced the killed one
        assert wait_state(srv, c, after, "done", "failed")["state"] == "done"
