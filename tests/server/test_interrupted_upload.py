"""Uploads interrupted at 20 random byte offsets (client killed; server killed too in some)
resume, end with the original SHA-256, and leave nothing duplicated."""

from __future__ import annotations

import random
import subprocess
import sys
from pathlib import Path

import httpx

from device.uploader import STATE_NAME, upload_pending
from shared.manifest import read_manifest
from shared.mcapio import file_sha256
from synth.live import live_server, make_session

CLIENT = Path(__file__).with_name("interrupted_client.py")
CHUNK = 64 << 10
INTERRUPTIONS_PER_FILE = 4  # x 5 segments = 20 interruptions


def _run_client(srv, sid, seg_path, sha, state, kill_after: int, checksum: bool):
    args = [srv.url, srv.device_token, sid, str(seg_path), sha, str(state), str(kill_after),
            str(CHUNK), "1" if checksum else "0"]  # fmt: skip
    return subprocess.run(
        [sys.executable, str(CLIENT), *args], capture_output=True, text=True, timeout=300
    )


def _offset(srv, sid: str, name: str, state: Path) -> int:
    from device.uploader import StateStore

    url = StateStore(state).file(sid, name).url
    if url is None:
        return 0
    r = httpx.head(url, headers={"Authorization": f"Bearer {srv.device_token}",
                                 "Tus-Resumable": "1.0.0"}, timeout=60)  # fmt: skip
    assert r.status_code == 200, r.text
    return int(r.headers["Upload-Offset"])


def test_upload_resumes_after_20_random_interruptions(tmp_path):
    rng = random.Random(20261213)
    srv = live_server(tmp_path / "srv")
    try:
        pi = tmp_path / "pi"
        session_dir = make_session(pi, segments=5, frames=90, seed=42)
        manifest = read_manifest(session_dir)
        sid, state = manifest.session_id, pi / STATE_NAME
        with srv.client(srv.device_token) as c:
            r = c.put(f"/api/v1/sessions/{sid}/manifest", content=manifest.model_dump_json(),
                      headers={"Content-Type": "application/json"})  # fmt: skip
            assert r.status_code == 200, r.text
        trial, resumed_from = 0, []
        for seg in manifest.segments:
            path = session_dir / seg.file
            checksum = rng.random() < 0.5
            previous = 0
            for _ in range(INTERRUPTIONS_PER_FILE):
                kill_after = rng.randrange(1, seg.bytes - previous)
                done = _run_client(srv, sid, path, seg.sha256, state, kill_after, checksum)
                assert done.returncode == -9, (done.returncode, done.stdout, done.stderr)
                trial += 1
                if trial % 4 == 0:  # the server dies too, and comes back
                    srv.proc.kill()
                    srv.proc.start()
                offset = _offset(srv, sid, seg.file, state)
                assert previous <= offset <= seg.bytes
                resumed_from.append(offset)
                previous = offset
            done = _run_client(srv, sid, path, seg.sha256, state, 0, checksum)
            assert done.returncode == 0, done.stderr
            stored = srv.data_root / "sessions" / sid / "raw" / seg.file
            assert file_sha256(stored) == seg.sha256
        assert trial == 20
        assert sum(1 for o in resumed_from if o > 0) >= 10  # most resumes did not start over

        raw = srv.data_root / "sessions" / sid / "raw"
        assert sorted(p.name for p in raw.iterdir()) == sorted(
            [s.file for s in manifest.segments] + ["session.json"]
        )
        assert list((srv.data_root / "uploads").glob("*.part")) == []
        with srv.client(srv.device_token) as c:
            files = c.get(f"/api/v1/sessions/{sid}/files").json()
        assert sorted(f["name"] for f in files) == [s.file for s in manifest.segments]
        assert all(f["state"] == "accepted" for f in files)

        again = upload_pending(pi, srv.url, srv.device_token)
        assert again.errors == [] and again.bytes_sent == 0
    finally:
        srv.proc.stop()
