"""Jobs the server queues by itself (ingest on completion, processing after it) get the
configured attempts, and processing follows ingest as `JOB_KINDS` declares."""

from __future__ import annotations

from tusclient.client import TusClient

from device.uploader import upload_pending
from synth.live import live_server, make_session


def test_automatic_jobs_get_the_configured_attempts(tmp_path, shared_data):
    srv = live_server(tmp_path, env={"VITAMIN_JOB_MAX_ATTEMPTS": "5"})
    try:
        pi = tmp_path / "pi"
        sid = make_session(pi, segments=1, frames=6, seed=51).name
        assert upload_pending(pi, srv.url, srv.device_token).errors == []
        with srv.client(srv.user_token) as c:

            def view() -> dict:
                return c.get(f"/api/v1/sessions/{sid}").json()

            srv.wait_for(lambda: view()["status"] == "verified", what="verified")
            assert [j["kind"] for j in view()["jobs"]] == ["ingest"]  # no GoPro file yet
            client = TusClient(
                f"{srv.url}/api/v1/uploads", headers={"Authorization": f"Bearer {srv.user_token}"}
            )
            clip = shared_data / "gopro" / "karma_hero5.mp4"
            meta = {"session_id": sid, "filename": "GOPR0001.MP4"}
            client.uploader(str(clip), chunk_size=4 << 20, metadata=meta).upload()
            jobs = srv.wait_for(
                lambda: [j for j in view()["jobs"] if j["kind"] == "process"] and view()["jobs"],
                what="a process job",
            )
        assert {j["kind"]: j["max_attempts"] for j in jobs} == {"ingest": 5, "process": 5}
    finally:
        srv.proc.stop()
