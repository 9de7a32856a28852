"""The session page shows the sync fit with its residual plot and the derived episodes."""

from __future__ import annotations

import json

from device.uploader import upload_pending
from server.demo_support import make_session

SYNC = {
    "scale": 1.000012,
    "offset_ns": 1765620000123456789,
    "drift_ppm": 12.0,
    "n_matches": 314,
    "residual_rms_ms": 0.81,
    "residual_max_ms": 2.47,
    "drift_known": True,
    "windows": [[0.0, 20.0]],
    "residuals": [{"t_s": 0.5 * i, "residual_ms": (-1) ** i * 0.3 * (i % 5)} for i in range(60)],
}
EPISODES = [
    {"index": 0, "start_ns": 1, "stop_ns": 2, "gopro_start_s": 12.25, "gopro_stop_s": 19.5,
     "valid": True, "reason": "ok"},
    {"index": 1, "start_ns": 3, "stop_ns": 4, "gopro_start_s": 25.0, "gopro_stop_s": 31.125,
     "valid": False, "reason": "outside the GoPro recording"},
]  # fmt: skip


def test_session_page_shows_sync_fit_and_episodes(server, tmp_path):
    pi = tmp_path / "pi"
    sid = make_session(pi, segments=1, frames=5, seed=71).name
    assert upload_pending(pi, server.url, server.device_token).errors == []
    derived = server.data_root / "sessions" / sid / "derived"
    derived.mkdir(parents=True, exist_ok=True)
    with server.client() as c:
        c.cookies.set("vitamin_token", server.user_token)
        before = c.get(f"/sessions/{sid}").text
        assert "Clock alignment" not in before
        (derived / "sync.json").write_text(json.dumps(SYNC))
        (derived / "episodes.json").write_text(json.dumps(EPISODES))
        html = c.get(f"/sessions/{sid}").text
    assert "1.000012000" in html and "1765620000123456789" in html
    assert "12.00 ppm" in html and "314" in html
    assert "rms 0.81 ms, max 2.47 ms" in html
    assert html.count("<polyline") >= 1 and "residual ms" in html
    assert "12.250 – 19.500" in html and "outside the GoPro recording" in html


def test_unsigned_pages_redirect_and_unknown_session_is_a_clear_404(server):
    with server.client() as c:
        r = c.get("/sessions/pi-test-nope")
        assert r.status_code == 303 and r.headers["location"] == "/login"
        c.cookies.set("vitamin_token", server.user_token)
        r = c.get("/sessions/pi-test-nope")
        assert r.status_code == 404 and "no session" in r.text
