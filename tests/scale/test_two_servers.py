"""Two `vitamin-server serve` processes on one catalog and one data root: an upload begun
on one resumes on the other, every job runs exactly once (PostgreSQL), and a server's start
leaves alone the GoPro checks the other is running."""

from __future__ import annotations

import socket
import subprocess
import time

import httpx
import pytest
from sqlalchemy import func, select

from device.uploader import upload_pending
from server.catalog import Catalog, FileKind, FileRow, FileState, Job, SessionRow
from server.config import ServerSettings
from shared.manifest import read_manifest
from shared.mcapio import file_sha256
from synth.live import ServerProcess, make_session, mint_token, start_server
from synth.waiting import wait_until

TUS = {"Tus-Resumable": "1.0.0"}


@pytest.fixture()
def two_servers(postgres, tmp_path, monkeypatch):
    url = postgres.new_database()
    monkeypatch.setenv("VITAMIN_DATABASE_URL", url)  # mint_token's settings read it too
    root = tmp_path / "shared-root"
    tokens = {"user": mint_token(root, "user", "alice"),
              "device": mint_token(root, "device", "pi-test")}  # fmt: skip
    env = {"VITAMIN_DATABASE_URL": url, "VITAMIN_MIN_FREE_BYTES": "0"}
    servers: list[ServerProcess] = []
    try:
        for name in ("a", "b"):
            servers.append(start_server(root, env=env, log_path=tmp_path / f"server-{name}.log"))
        yield servers, tokens, Catalog(url)
    finally:
        for srv in servers:
            srv.stop()


def _client(srv: ServerProcess, token: str) -> httpx.Client:
    return httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {token}"},
                        timeout=60)  # fmt: skip


def _status(c: httpx.Client, session_id: str) -> str:
    return c.get(f"/api/v1/sessions/{session_id}").json()["status"]


def test_upload_begun_on_one_server_resumes_on_the_other(two_servers, tmp_path):
    (a, b), tokens, _ = two_servers
    session = make_session(tmp_path / "pi", segments=1, frames=20)
    manifest = read_manifest(session)
    seg = session / manifest.segments[0].file
    data = seg.read_bytes()
    half = len(data) // 2
    with _client(a, tokens["device"]) as ca, _client(b, tokens["device"]) as cb:
        json_body = {"Content-Type": "application/json"}
        r = ca.put(f"/api/v1/sessions/{manifest.session_id}/manifest",
                   content=manifest.model_dump_json(), headers=json_body)  # fmt: skip
        assert r.status_code in (200, 201), r.text
        r = ca.post("/api/v1/uploads", headers={**TUS, "Upload-Length": str(len(data)),
                    "Upload-Metadata": _metadata(manifest.session_id, seg.name)})  # fmt: skip
        assert r.status_code == 201, r.text
        path = httpx.URL(r.headers["Location"]).path  # the same upload, on either server
        patch = {**TUS, "Content-Type": "application/offset+octet-stream"}
        r = ca.patch(path, headers={**patch, "Upload-Offset": "0"}, content=data[:half])
        assert r.status_code == 204, r.text

        r = cb.head(path, headers=TUS)  # server b knows the upload and its offset
        assert (r.status_code, r.headers["Upload-Offset"]) == (200, str(half))
        r = cb.patch(path, headers={**patch, "Upload-Offset": str(half)}, content=data[half:])
        assert (r.status_code, r.headers["Upload-Offset"]) == (204, str(len(data)))

        files = {
            f["name"]: f for f in ca.get(f"/api/v1/sessions/{manifest.session_id}/files").json()
        }
        assert files[seg.name]["sha256"] == file_sha256(seg)
    with _client(a, tokens["user"]) as user:
        assert wait_until(lambda: _status(user, manifest.session_id) == "verified", "verified")


def _metadata(session_id: str, name: str) -> str:
    import base64

    enc = lambda v: base64.b64encode(v.encode()).decode()  # noqa: E731
    return f"session_id {enc(session_id)},filename {enc(name)}"


def test_each_job_runs_once_with_two_servers(two_servers, tmp_path):
    (a, b), tokens, catalog = two_servers
    ids = []
    for i, srv in enumerate((a, b, a, b)):  # sessions arrive on both servers
        pi = tmp_path / f"pi-{i}"
        ids.append(read_manifest(make_session(pi, segments=1, frames=10, seed=i)).session_id)
        assert not upload_pending(pi, srv.url, tokens["device"]).errors
    with _client(a, tokens["user"]) as user:
        wait_until(lambda: all(_status(user, s) == "verified" for s in ids), "all verified")

    def settled() -> list[Job] | None:
        with catalog.session() as db:
            jobs = db.scalars(select(Job)).all()
        return jobs if all(j.state in ("done", "failed") for j in jobs) else None

    jobs = wait_until(settled, "every job finished")
    assert {j.session_id for j in jobs if j.kind == "ingest"} == set(ids)
    assert {j.attempts for j in jobs} == {1}, [(j.id, j.kind, j.attempts) for j in jobs]
    with catalog.session() as db:  # no job queued twice for the same work
        dup = db.execute(
            select(Job.kind, Job.session_id, Job.params_json, func.count())
            .group_by(Job.kind, Job.session_id, Job.params_json)
            .having(func.count() > 1)
        ).all()
    assert dup == []
    # each job was claimed by exactly one of the two servers, once
    claims = [int(line.split("job ", 1)[1].split()[0])
              for name in ("a", "b")
              for line in (tmp_path / f"server-{name}.log").read_text().splitlines()
              if line.endswith(" claimed")]  # fmt: skip
    assert sorted(claims) == sorted(j.id for j in jobs)
    catalog.dispose()


def test_a_starting_server_keeps_the_checks_another_is_running(tmp_path):
    """A server's start releases the GoPro checks their servers left unfinished (dead
    process, lease run out, no lease) and keeps the one a running server holds. Two
    processes on one SQLite catalog: the rule is the same on PostgreSQL."""
    root = tmp_path / "root"
    mint_token(root, "user", "alice")
    a = start_server(root, log_path=tmp_path / "server-a.log")
    b = None
    try:
        catalog = Catalog(ServerSettings(data=root).resolved_database_url())
        dead = subprocess.Popen(["true"])
        dead.wait()
        host, t = socket.gethostname(), time.time()
        claims = {"live.MP4": (f"{host}:{a.process.pid}", t + 600),
                  "dead.MP4": (f"{host}:{dead.pid}", t + 600),
                  "expired.MP4": (f"{host}:{a.process.pid}", t - 1),
                  "old.MP4": (None, None)}  # fmt: skip
        with catalog.session() as db:
            db.add(SessionRow(id="pi-test-1", device_id="pi-test", started_at="2026-12-18"))
            db.flush()
            for name, (owner, until) in claims.items():
                row = FileRow(session_id="pi-test-1", kind=FileKind.GOPRO, name=name, bytes=1)
                row.state, row.checked_by, row.check_until = FileState.CHECKING, owner, until
                db.add(row)
        b = start_server(root, log_path=tmp_path / "server-b.log")
        with catalog.session() as db:
            left = db.scalars(select(FileRow.name).where(FileRow.state == FileState.CHECKING))
            assert list(left) == ["live.MP4"]
        catalog.dispose()
        assert "released 3 GoPro checks" in (tmp_path / "server-b.log").read_text()
    finally:
        for srv in (a, b):
            if srv is not None:
                srv.stop()
