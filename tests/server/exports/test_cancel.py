"""A cancelled export leaves nothing: not at its destination, not half-written under the
data root. Through the real server, with the real export job held mid-way by a gate
(synth.job_gates) until the test has cancelled it, so nothing depends on timing."""

from __future__ import annotations

import os

import pytest

from server.catalog import Catalog
from server.config import ServerSettings
from server.jobs import enqueue
from synth.live import live_server
from synth.processed_session import copy_processed_session

from .conftest import OPTIONS


@pytest.fixture
def server(tmp_path, processed):
    env = {"VITAMIN_JOB_WORKERS": "1", "VITAMIN_JOB_CANCEL_GRACE_S": "2"}
    live = live_server(tmp_path, env=env, module="synth.job_gates")
    session = copy_processed_session(processed, live.data_root)
    yield live, session
    live.proc.stop()


def _queue_export(live, kind: str, session_id: str, name: str) -> int:
    options = OPTIONS.model_copy(update={"workers": 1}).model_dump(mode="json")
    params = {"format": "pretrain", "name": name, "session_ids": [session_id], "options": options}
    catalog = Catalog(ServerSettings(data=live.data_root).resolved_database_url())
    try:
        with catalog.session() as s:
            return enqueue(s, kind, None, params=params).id
    finally:
        catalog.dispose()


def _final(live, client, job_id: int) -> dict:
    def ended():
        job = client.get(f"/api/v1/jobs/{job_id}").json()
        return job if job["state"] in ("done", "failed", "cancelled") else None

    return live.wait_for(ended, timeout_s=180, what=f"job {job_id} to end")


def _partials(exports) -> list:
    return sorted(p.name for p in exports.glob(".*.partial-*"))


@pytest.mark.parametrize(
    ("kind", "how"),
    [("gated_export", "cancelled by request"), ("stuck_export", "its worker was killed")],
)
def test_a_cancelled_export_leaves_nothing(server, kind, how):
    live, session = server
    exports = live.data_root / "exports"
    with live.client(live.user_token) as c:
        job_id = _queue_export(live, kind, session.session_id, "pre")
        midway = live.data_root / "gates" / f"{job_id}.midway"
        live.wait_for(midway.exists, timeout_s=180, what="the export to be mid-way")
        (partial,) = _partials(exports)  # it is writing beside its destination
        assert partial.startswith(".pre.zarr.zip.partial-")
        worker_pid = int(c.get(f"/api/v1/jobs/{job_id}").json()["worker"].rpartition(":")[2])

        r = c.post(f"/api/v1/jobs/{job_id}/cancel")
        assert r.status_code == 202 and r.json()["state"] == "cancelling", r.text
        job = _final(live, c, job_id)
        assert job["state"] == "cancelled" and how in job["message"], job
        assert sorted(p.name for p in exports.iterdir()) == []  # no dataset, no provenance
        assert c.get("/api/v1/exports").json() == []
        if kind == "stuck_export":
            with pytest.raises(ProcessLookupError):
                os.kill(worker_pid, 0)  # reaped before the partial folder was removed

        c.cookies.set("vitamin_token", live.user_token)
        page = c.get("/exports").text  # the page lists the job, ended: no Cancel button
        assert f'<tr data-job="{job_id}">' in page and "cancel-job" not in page
