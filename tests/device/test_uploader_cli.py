"""`vitamin-device upload` and `status` with a real config, and the daemon waiting out a
server that is away."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

from device.uploader import backlog, run_upload_daemon
from synth.live import ServerProcess, free_port, live_server, make_session, mint_token


def _device(*args):
    return subprocess.run(
        [sys.executable, "-m", "device.cli", *args], capture_output=True, text=True, timeout=300
    )


def test_upload_once_and_status_backlog(tmp_path):
    srv = live_server(tmp_path / "srv")
    try:
        pi = tmp_path / "pi"
        session_dir = make_session(pi, segments=2, frames=5, seed=61)
        cfg = tmp_path / "device.toml"
        cfg.write_text(
            f'device_id = "pi-test"\ndata_dir = "{pi}"\n'
            f'[server]\nurl = "{srv.url}"\ntoken = "{srv.device_token}"\n'
            "delete_after_upload = true\n"
        )
        size = sum(p.stat().st_size for p in session_dir.glob("*.mcap"))
        before = _device("status", "-c", str(cfg))
        assert json.loads(before.stdout)["upload_backlog"] == {
            "sessions": 1,
            "files": 2,
            "bytes": size,
        }
        r = _device("upload", "--once", "-c", str(cfg))
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["deleted"] == [session_dir.name]
        after = json.loads(_device("status", "-c", str(cfg)).stdout)
        assert after["upload_backlog"] == {"sessions": 0, "files": 0, "bytes": 0}
    finally:
        srv.proc.stop()


def test_upload_without_server_config_fails_in_one_line(tmp_path):
    cfg = tmp_path / "device.toml"
    cfg.write_text(f'device_id = "pi-test"\ndata_dir = "{tmp_path}"\n')
    r = _device("upload", "--once", "-c", str(cfg))
    assert r.returncode == 1 and "server.url" in r.stderr and len(r.stderr.splitlines()) == 1


def test_daemon_retries_until_the_server_is_back(tmp_path):
    root, port = tmp_path / "srv", free_port()
    token = mint_token(root, "device", "pi-test")
    pi = tmp_path / "pi"
    make_session(pi, segments=2, frames=5, seed=62)
    stop = threading.Event()
    daemon = threading.Thread(
        target=run_upload_daemon,
        args=(pi, f"http://127.0.0.1:{port}", token),
        kwargs={"poll_s": 0.2, "max_backoff_s": 1.0, "stop": stop},
        daemon=True,
    )
    daemon.start()
    proc = None
    try:
        assert not stop.wait(2.0) and backlog(pi).files == 2  # server away: nothing lost
        proc = ServerProcess(root, port, log_path=tmp_path / "server.log").start()
        pause = threading.Event()
        for _ in range(600):  # poll up to 2 minutes
            if backlog(pi).files == 0:
                break
            pause.wait(0.2)
        assert backlog(pi).files == 0
    finally:
        stop.set()
        daemon.join(timeout=60)
        if proc is not None:
            proc.stop()
