"""A PATCH whose client goes away mid-body: without a checksum the bytes that arrived are
kept (the next PATCH resumes after them); with one they cannot be verified and are dropped."""

from __future__ import annotations

import socket
import time
from urllib.parse import urlsplit

import pytest

from shared.manifest import read_manifest
from synth.live import make_session

JSON = {"Content-Type": "application/json"}


@pytest.fixture(scope="module")
def segment(server, tmp_path_factory):
    session_dir = make_session(tmp_path_factory.mktemp("pi"), segments=2, frames=40, seed=23)
    manifest = read_manifest(session_dir)
    with server.client(server.device_token) as c:
        body = (session_dir / "session.json").read_bytes()
        r = c.put(f"/api/v1/sessions/{manifest.session_id}/manifest", content=body, headers=JSON)
        assert r.status_code == 200, r.text
    return manifest.session_id, session_dir


def _cut_patch(url: str, location: str, token: str, data: bytes, sent: int, extra: str = ""):
    """PATCH at offset 0 announcing all of `data`; the client leaves after `sent` bytes."""
    host, port = urlsplit(url).hostname, urlsplit(url).port
    head = (
        f"PATCH {location} HTTP/1.1\r\nHost: {host}:{port}\r\n"
        f"Authorization: Bearer {token}\r\nTus-Resumable: 1.0.0\r\nUpload-Offset: 0\r\n"
        f"Content-Type: application/offset+octet-stream\r\nContent-Length: {len(data)}\r\n"
        f"{extra}\r\n"
    )
    with socket.create_connection((host, port), timeout=30) as s:
        s.sendall(head.encode() + data[:sent])
        s.shutdown(socket.SHUT_WR)  # the client is gone; the server sees the body end early
        s.recv(1024)  # whatever it answers (or nothing) once it noticed


def _offset_when(c, tus, location: str, expected: int, timeout_s: float = 60.0) -> int:
    """The upload's offset once it reads `expected` (or the last one seen at the deadline)."""
    deadline = time.monotonic() + timeout_s
    while True:
        offset = int(c.head(location, headers=tus.TUS).headers["Upload-Offset"])
        if offset == expected or time.monotonic() > deadline:
            return offset
        time.sleep(0.05)


@pytest.mark.parametrize("checksum", [False, True])
def test_cut_short_patch(server, segment, tus, checksum):
    sid, session_dir = segment
    name = "segment_0000.mcap" if not checksum else "segment_0001.mcap"
    data = (session_dir / name).read_bytes()
    sent = len(data) // 3
    with server.client(server.device_token) as c:
        location = tus.create(c, sid, name, len(data)).headers["Location"]
        extra = f"Upload-Checksum: {tus.sha1_header(data)}\r\n" if checksum else ""
        _cut_patch(server.url, location, server.device_token, data, sent, extra)
        # HEAD does not wait for a PATCH still in flight; the next PATCH does (per-upload
        # lock), so with the checksum a PATCH from 0 must go through
        expected = 0 if checksum else sent
        offset = _offset_when(c, tus, location, expected)
        assert offset == expected
        r = tus.patch(c, location, offset, data[offset:])
        assert r.status_code == 204, r.text
        assert int(r.headers["Upload-Offset"]) == len(data)
        files = {f["name"]: f for f in c.get(f"/api/v1/sessions/{sid}/files").json()}
    assert files[name]["state"] == "accepted"
    assert (server.data_root / "sessions" / sid / "raw" / name).read_bytes() == data
