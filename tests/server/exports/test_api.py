"""Exports and datasets through the real server: jobs queued by the API, the list, the
download, the exports page."""

from __future__ import annotations

import pytest

from synth.live import live_server
from synth.processed_session import copy_processed_session

from .conftest import OPTIONS


@pytest.fixture
def server(tmp_path, processed):
    live = live_server(tmp_path)
    session = copy_processed_session(processed, live.data_root)
    yield live, session
    live.proc.stop()


def _wait_job(live, client, job_id):
    def done():
        job = client.get(f"/api/v1/jobs/{job_id}").json()
        return job if job["state"] in ("done", "failed") else None

    return live.wait_for(done, timeout_s=180, what=f"job {job_id}")


def test_export_job_list_download_and_page(server):
    live, session = server
    with live.client(live.user_token) as c:
        options = OPTIONS.model_copy(update={"workers": 1}).model_dump(mode="json")
        r = c.post("/api/v1/exports", json={"format": "pretrain", "name": "pre",
                   "session_ids": [session.session_id], "options": options})  # fmt: skip
        assert r.status_code == 202, r.text
        job = _wait_job(live, c, r.json()["id"])
        assert job["state"] == "done", job
        (view,) = c.get("/api/v1/exports").json()
        assert view["name"] == "pre.zarr.zip" and view["format"] == "pretrain"
        assert (view["episodes"], view["frames"]) == (3, 539)
        path = live.data_root / "exports" / "pre.zarr.zip"
        assert view["bytes"] == path.stat().st_size
        got = c.get("/api/v1/exports/pre.zarr.zip/download")
        assert got.status_code == 200 and got.content == path.read_bytes()
        assert c.get("/api/v1/exports/../sessions/download").status_code == 404
        c.cookies.set("vitamin_token", live.user_token)
        page = c.get("/exports")
        assert "pre.zarr.zip" in page.text and "539" in page.text
        bad = c.post("/api/v1/exports", json={"format": "umi", "name": "bad",
                     "session_ids": ["pi-synth-20990101T000000Z"]})  # fmt: skip
        failed = _wait_job(live, c, bad.json()["id"])
        assert failed["state"] == "failed" and "no such session" in failed["message"]


def test_a_dataset_is_built_by_its_job(server):
    live, session = server
    with live.client(live.user_token) as c:
        body = {
            "name": "grasp",
            "format": "umi",
            "task": "pick the cube",
            "options": OPTIONS.model_copy(update={"workers": 1}).model_dump(mode="json"),
        }
        r = c.post("/api/v1/datasets", json=body)
        assert r.status_code == 202, r.text
        assert _wait_job(live, c, r.json()["id"])["state"] == "done"
        (ds,) = c.get("/api/v1/datasets").json()
        assert ds["last_build"]["sessions"] == [session.session_id]
        assert ds["last_build"]["episodes"] == 2 and ds["last_build"]["frames"] == 389
        assert c.post("/api/v1/datasets", json=body).status_code == 409
        names = [e["name"] for e in c.get("/api/v1/exports").json()]
        assert names == ["grasp/dataset.zarr.zip"]
