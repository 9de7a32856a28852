"""An SD card copy imported with the CLI: verification, then the processing job the server
queues (server.pipeline.process), then the sync fit on the session page."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import httpx

from synth.gopro_session import SessionSpec, generate_session
from synth.live import mint_token, start_server


def test_import_queues_verification_then_processing(tmp_path):
    spec = SessionSpec(duration_s=20, phase_s=6, episodes=((8.0, 12.0),))
    synthetic = generate_session(tmp_path / "card", spec)
    raw = synthetic.session_dir / "raw"
    chapters = sorted((raw / "gopro").glob("*.MP4"))
    root = tmp_path / "server"
    user = mint_token(root, "user", "u")
    srv = start_server(root, log_path=tmp_path / "server.log")
    try:
        gopro_args = [a for c in chapters for a in ("--gopro", str(c))]
        cmd = [sys.executable, "-m", "server.cli", "import", str(raw), *gopro_args]
        r = subprocess.run([*cmd, "--data", str(root)], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        sid = synthetic.session_dir.name
        headers = {"Authorization": f"Bearer {user}"}

        def process_job():
            view = httpx.get(f"{srv.url}/api/v1/sessions/{sid}", headers=headers).json()
            jobs = {j["kind"]: j for j in view["jobs"]}
            done = jobs.get("process", {}).get("state") in ("done", "failed")
            return (view, jobs) if done else None

        view, jobs = _poll(process_job)
        assert view["status"] == "verified" and jobs["ingest"]["state"] == "done"
        assert jobs["process"]["state"] == "done", jobs["process"]["message"]
        sync = json.loads((root / "sessions" / sid / "derived" / "sync.json").read_text())
        html = httpx.get(f"{srv.url}/sessions/{sid}", cookies={"vitamin_token": user}).text
        assert "Clock alignment" in html and f"<dd>{sync['n_matches']}</dd>" in html

        cmd = [sys.executable, "-m", "server.cli", "process", sid, "--json", "--data", str(root)]
        again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert again.returncode == 0, again.stderr
        assert json.loads(again.stdout)["session_id"] == sid
    finally:
        srv.stop()


def _poll(fn, timeout_s: float = 300.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if value := fn():
            return value
        time.sleep(0.5)
    raise AssertionError("the processing job did not finish")
