"""Raw tus requests for tests that need to send what a well-behaved client would not."""

from __future__ import annotations

import base64
import hashlib

import httpx

TUS = {"Tus-Resumable": "1.0.0"}


def metadata(**items: str) -> str:
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in items.items())


def create(c: httpx.Client, session_id: str, name: str, length: int, **extra) -> httpx.Response:
    headers = {**TUS, "Upload-Length": str(length)}
    headers["Upload-Metadata"] = metadata(session_id=session_id, filename=name, **extra)
    return c.post("/api/v1/uploads", headers=headers)


def patch(
    c: httpx.Client, location: str, offset: int, data: bytes, checksum: str | None = None
) -> httpx.Response:
    headers = {
        **TUS,
        "Upload-Offset": str(offset),
        "Content-Type": "application/offset+octet-stream",
    }
    if checksum is not None:
        headers["Upload-Checksum"] = checksum
    return c.patch(location, headers=headers, content=data)


def sha1_header(data: bytes) -> str:
    return "sha1 " + base64.b64encode(hashlib.sha1(data).digest()).decode()


def upload(c: httpx.Client, session_id: str, name: str, data: bytes) -> httpx.Response:
    """Create and send in one PATCH; returns the PATCH's response."""
    r = create(c, session_id, name, len(data))
    assert r.status_code == 201, r.text
    return patch(c, r.headers["Location"], 0, data)
