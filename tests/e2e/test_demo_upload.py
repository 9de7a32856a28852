"""The demo's second stage: a session recorded by the real recorder (synthetic cameras)
goes up with the uploader and is verified by the server."""

from __future__ import annotations

import httpx

from synth.live import upload_demo
from synth.recorded import record_synthetic_session


def test_recorded_session_is_uploaded_and_verified(tmp_path):
    pi = tmp_path / "pi"
    recorded = record_synthetic_session(
        pi, episodes=1, episode_s=0.5, sync_window_s=0.5, width=160, height=120, pause_s=0.3
    )
    demo = upload_demo(pi, tmp_path / "server", log_path=tmp_path / "server.log")
    try:
        sid = recorded.manifest.session_id
        assert demo.session_urls == [f"{demo.server.url}/sessions/{sid}"]
        headers = {"Authorization": f"Bearer {demo.user_token}"}
        view = httpx.get(f"{demo.server.url}/api/v1/sessions/{sid}", headers=headers).json()
        assert view["status"] == "verified"
        assert view["episodes"] == 1
        names = sorted(f["name"] for f in view["files"])
        assert names == [s.file for s in recorded.manifest.segments]
        page = httpx.get(demo.session_urls[0], cookies={"vitamin_token": demo.user_token})
        assert page.status_code == 200 and sid in page.text
    finally:
        demo.server.stop()
