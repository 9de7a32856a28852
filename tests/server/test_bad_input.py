"""Bad input gets a clear 4xx, the server stays up and nothing accepted is lost."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator

import pytest

from device.uploader import upload_pending
from shared.manifest import read_manifest
from shared.mcapio import file_sha256
from synth.live import LiveServer, live_server, make_session

MAX_UPLOAD = 4 << 20
MAX_MANIFEST = 64 << 10


@pytest.fixture(scope="module")
def srv(tmp_path_factory) -> Iterator[LiveServer]:
    env = {
        "VITAMIN_MAX_UPLOAD_BYTES": str(MAX_UPLOAD),
        "VITAMIN_MAX_MANIFEST_BYTES": str(MAX_MANIFEST),
    }
    s = live_server(tmp_path_factory.mktemp("bad"), env=env)
    yield s
    s.proc.stop()


JSON = {"Content-Type": "application/json"}


@pytest.fixture(scope="module")
def session(srv, tmp_path_factory, tus):
    """A session of pi-test on the server with its manifest and segment 0 accepted."""
    session_dir = make_session(tmp_path_factory.mktemp("pi"), segments=3, frames=5, seed=7)
    manifest = read_manifest(session_dir)
    sid = manifest.session_id
    with srv.client(srv.device_token) as c:
        r = c.put(f"/api/v1/sessions/{sid}/manifest", content=_body(session_dir), headers=JSON)
        assert r.status_code == 200, r.text
        data = (session_dir / "segment_0000.mcap").read_bytes()
        assert tus.upload(c, sid, "segment_0000.mcap", data).status_code == 204
    return session_dir, manifest


def _body(session_dir) -> bytes:
    return (session_dir / "session.json").read_bytes()


def _detail(r) -> str:
    return r.json()["detail"] if r.headers.get("content-type") == "application/json" else ""


@pytest.fixture(autouse=True)
def still_up(srv):
    yield
    with srv.client() as c:
        assert c.get("/healthz").status_code == 200


def test_missing_or_wrong_token(srv, session, tus):
    sid = session[1].session_id
    for token in (None, "vtm_0000000000000000_wrongwrongwrongwrongwrong", "garbage"):
        with srv.client(token) as c:
            for method, path in [
                ("GET", "/api/v1/sessions"),
                ("GET", f"/api/v1/sessions/{sid}"),
                ("PUT", f"/api/v1/sessions/{sid}/manifest"),
                ("POST", "/api/v1/uploads"),
                ("GET", "/api/v1/whoami"),
            ]:
                r = c.request(method, path, content=b"{}")
                assert r.status_code == 401, (method, path, r.text)
                assert "token" in _detail(r)
                assert r.headers["WWW-Authenticate"].startswith("Bearer")
            # tus clients read Tus-Resumable on every answer of the upload routes
            r = tus.create(c, sid, "segment_0001.mcap", 10)
            assert r.status_code == 401 and r.headers["Tus-Resumable"] == "1.0.0"
            r = c.head("/api/v1/uploads/0123abcd", headers=tus.TUS)
            assert r.status_code == 401 and r.headers["Tus-Resumable"] == "1.0.0"


def test_device_cannot_touch_another_devices_session(srv, session, tus):
    session_dir, manifest = session
    sid = manifest.session_id
    with srv.client(srv.other_token) as c:
        assert c.get(f"/api/v1/sessions/{sid}").status_code == 403
        r = c.put(f"/api/v1/sessions/{sid}/manifest", content=_body(session_dir), headers=JSON)
        assert r.status_code == 403 and "pi-other" in _detail(r)
        r = tus.create(c, sid, "segment_0001.mcap", manifest.segments[1].bytes)
        assert r.status_code == 403
        assert c.get("/api/v1/sessions").json() == []  # sees none of pi-test's sessions
    with srv.client(srv.device_token) as c:
        location = tus.create(c, sid, "segment_0001.mcap", manifest.segments[1].bytes)
        location = location.headers["Location"]
    with srv.client(srv.other_token) as c:
        assert c.head(location, headers=tus.TUS).status_code == 403
        r = tus.patch(c, location, 0, (session_dir / "segment_0001.mcap").read_bytes())
        assert r.status_code == 403 and r.headers["Tus-Resumable"] == "1.0.0"
    with srv.client(srv.device_token) as c:
        assert c.head(location, headers=tus.TUS).headers["Upload-Offset"] == "0"


@pytest.mark.parametrize(
    "name",
    ["../../etc/passwd", "/etc/passwd", "segment_0000.mcap/../../x", "..", ".x.MP4",
     "a/b.MP4", "segment_1.mcap", "GOPR0001.MP4\x00.txt", "..\\x.MP4"],
)  # fmt: skip
def test_path_traversal_names_are_refused(srv, session, tus, name):
    sid = session[1].session_id
    with srv.client(srv.user_token) as c:
        r = tus.create(c, sid, name, 10)
        assert r.status_code == 400 and "not allowed" in _detail(r)
    assert not any(p.name == "passwd" for p in srv.data_root.rglob("*"))


def test_traversal_in_session_ids(srv, tus):
    with srv.client(srv.user_token) as c:
        assert c.get("/api/v1/sessions/..%2F..%2Fetc").status_code in (404, 422)
        r = tus.create(c, "../../etc", "GOPR0001.MP4", 10)
        assert r.status_code == 404 and "no session" in _detail(r)
        assert c.get("/sessions/x/thumbs/..%2F..%2Fcatalog.sqlite").status_code in (401, 404)


def test_oversize_upload_and_body(srv, session, tus):
    sid = session[1].session_id
    with srv.client(srv.user_token) as c:
        r = tus.create(c, sid, "GOPR0009.MP4", MAX_UPLOAD + 1)
        assert r.status_code == 413 and "limit" in _detail(r)
        loc = tus.create(c, sid, "GOPR0009.MP4", 100).headers["Location"]
        r = tus.patch(c, loc, 0, b"x" * 101)
        assert r.status_code == 413 and "Upload-Length" in _detail(r)
        assert c.head(loc, headers=tus.TUS).headers["Upload-Offset"] == "0"
        big = json.dumps({"session_id": sid, "pad": "x" * MAX_MANIFEST}).encode()
        r = c.put(f"/api/v1/sessions/{sid}/manifest", content=big)
        assert r.status_code == 413


def test_chunk_checksum_mismatch(srv, session, tus):
    session_dir, manifest = session
    data = (session_dir / "segment_0002.mcap").read_bytes()
    with srv.client(srv.device_token) as c:
        loc = tus.create(c, manifest.session_id, "segment_0002.mcap", len(data))
        loc = loc.headers["Location"]
        r = tus.patch(c, loc, 0, data[:1000], checksum=tus.sha1_header(b"other bytes"))
        assert r.status_code == 460 and "Upload-Checksum" in _detail(r)
        assert c.head(loc, headers=tus.TUS).headers["Upload-Offset"] == "0"
        r = tus.patch(c, loc, 0, data[:1000], checksum="crc99 AAAA")
        assert r.status_code == 400 and "not supported" in _detail(r)
        r = tus.patch(c, loc, 0, data[:1000], checksum=tus.sha1_header(data[:1000]))
        assert r.status_code == 204 and r.headers["Upload-Offset"] == "1000"
        r = tus.patch(c, loc, 0, data[1000:])
        assert r.status_code == 409 and "1000" in _detail(r)
        r = tus.patch(c, loc, 1000, data[1000:])
        assert r.status_code == 204
    stored = srv.data_root / "sessions" / manifest.session_id / "raw" / "segment_0002.mcap"
    assert file_sha256(stored) == manifest.segments[2].sha256


def test_file_sha256_must_match_the_manifest(srv, session, tus):
    session_dir, manifest = session
    data = bytearray((session_dir / "segment_0001.mcap").read_bytes())
    assert len(data) < MAX_UPLOAD
    data[len(data) // 2] ^= 0xFF
    with srv.client(srv.device_token) as c:
        loc = tus.create(c, manifest.session_id, "segment_0001.mcap", len(data))
        loc = loc.headers["Location"]
        r = tus.patch(c, loc, 0, bytes(data))
        assert r.status_code == 460 and "manifest" in _detail(r)
        assert c.head(loc, headers=tus.TUS).status_code == 410  # start again
        files = {
            f["name"]: f for f in c.get(f"/api/v1/sessions/{manifest.session_id}/files").json()
        }
    assert files["segment_0001.mcap"]["state"] == "pending"
    assert not (
        srv.data_root / "sessions" / manifest.session_id / "raw" / "segment_0001.mcap"
    ).exists()


def _session_with_bad_segment(tmp_path, srv, data: bytes, seed: int) -> str:
    session_dir = make_session(tmp_path, segments=1, frames=3, seed=seed)
    (session_dir / "segment_0000.mcap").write_bytes(data)
    manifest = json.loads(_body(session_dir))
    manifest["segments"][0].update(sha256=file_sha256(session_dir / "segment_0000.mcap"),
                                   bytes=len(data))  # fmt: skip
    with srv.client(srv.device_token) as c:
        r = c.put(f"/api/v1/sessions/{manifest['session_id']}/manifest", json=manifest)
        assert r.status_code == 200, r.text
    return manifest["session_id"]


def test_truncated_and_non_mcap_segments(srv, tus, tmp_path):
    good = make_session(tmp_path / "good", segments=1, frames=10, seed=11)
    whole = (good / "segment_0000.mcap").read_bytes()
    for i, data in enumerate([whole[: len(whole) * 2 // 3], os.urandom(5000)]):
        sid = _session_with_bad_segment(tmp_path / str(i), srv, data, seed=20 + i)
        with srv.client(srv.device_token) as c:
            r = tus.upload(c, sid, "segment_0000.mcap", data)
            assert r.status_code == 422 and "MCAP" in _detail(r)
            assert c.get(f"/api/v1/sessions/{sid}").json()["status"] == "receiving"


def test_manifests_that_do_not_validate(srv, session):
    session_dir, manifest = session
    sid = manifest.session_id
    good = json.loads(_body(session_dir))
    bad_bodies = [
        b"not json",
        json.dumps({**good, "started_at": "yesterday"}).encode(),
        json.dumps({k: v for k, v in good.items() if k != "device_id"}).encode(),
        json.dumps({**good, "segments": [{"file": "../x.mcap", "sha256": "0" * 64}]}).encode(),
        json.dumps({**good, "format": "vitamin.session/99"}).encode(),
    ]  # fmt: skip
    with srv.client(srv.device_token) as c:
        for body in bad_bodies:
            r = c.put(f"/api/v1/sessions/{sid}/manifest", content=body,
                      headers={"Content-Type": "application/json"})  # fmt: skip
            assert r.status_code == 422, r.text
            assert r.json()["detail"]
        r = c.put(f"/api/v1/sessions/{sid}-x/manifest", content=_body(session_dir), headers=JSON)
        assert r.status_code == 422 and "not" in _detail(r)
        changed = {**good, "segments": [{**good["segments"][0], "sha256": "f" * 64}]}
        r = c.put(f"/api/v1/sessions/{sid}/manifest", json=changed)
        assert r.status_code == 409 and "accepted" in _detail(r)
        view = c.get(f"/api/v1/sessions/{sid}").json()
    assert read_manifest(srv.data_root / "sessions" / sid / "raw").segments == manifest.segments
    assert len(view["files"]) == 3


def test_gopro_file_that_is_not_a_video(srv, session, tus):
    sid = session[1].session_id
    with srv.client(srv.user_token) as c:
        r = tus.upload(c, sid, "GOPR0042.MP4", b"\x00\x00\x00\x18ftypmp42" + os.urandom(4000))
        assert r.status_code == 422 and "video" in _detail(r)
        files = c.get(f"/api/v1/sessions/{sid}/files").json()
    assert all(f["name"] != "GOPR0042.MP4" for f in files)
    assert not (srv.data_root / "sessions" / sid / "raw" / "gopro" / "GOPR0042.MP4").exists()


def test_bad_tus_headers(srv, session, tus):
    sid = session[1].session_id
    with srv.client(srv.user_token) as c:
        r = c.post("/api/v1/uploads", headers={"Upload-Length": "10"})
        assert r.status_code == 412 and "Tus-Resumable" in _detail(r)
        r = c.post("/api/v1/uploads", headers={**tus.TUS, "Upload-Length": "-5"})
        assert r.status_code == 422
        r = c.post("/api/v1/uploads", headers={**tus.TUS, "Upload-Length": "5",
                                               "Upload-Metadata": "filename ***"})  # fmt: skip
        assert r.status_code == 400 and "base64" in _detail(r)
        loc = tus.create(c, sid, "GOPR0010.MP4", 10).headers["Location"]
        r = c.patch(loc, headers={**tus.TUS, "Upload-Offset": "0"}, content=b"0123456789")
        assert r.status_code == 415
        assert c.head("/api/v1/uploads/doesnotexist", headers=tus.TUS).status_code == 404
        assert c.delete(loc, headers=tus.TUS).status_code == 204
        assert c.head(loc, headers=tus.TUS).status_code == 410


def test_stale_unfinished_uploads_expire(srv, session, tmp_path, tus):
    from server.api.uploads import expire_stale_uploads
    from server.catalog import Catalog
    from server.config import ServerSettings
    from server.context import ServerContext
    from server.storage import DataRoot

    session_dir, manifest = session
    with srv.client(srv.device_token) as c:
        loc = tus.create(c, manifest.session_id, "segment_0001.mcap", manifest.segments[1].bytes)
        loc = loc.headers["Location"]
        assert tus.patch(c, loc, 0, b"\x89MCAP0\r\n").status_code == 204
    settings = ServerSettings(data=srv.data_root)
    catalog = Catalog(settings.resolved_database_url())
    ctx = ServerContext(settings, DataRoot(srv.data_root), catalog, executor=None)
    assert expire_stale_uploads(ctx, max_age_s=3600) == 0  # fresh: kept
    upload_id = loc.rsplit("/", 1)[1]
    assert (srv.data_root / "uploads" / f"{upload_id}.part").exists()
    assert expire_stale_uploads(ctx, max_age_s=-1) >= 1  # as if untouched for long
    catalog.dispose()
    with srv.client(srv.device_token) as c:
        assert c.head(loc, headers=tus.TUS).status_code == 410
    assert not (srv.data_root / "uploads" / f"{upload_id}.part").exists()


def test_a_full_data_disk_refuses_uploads_with_507_and_the_device_keeps_its_data(tmp_path):
    # a floor above the disk's size: the server's disk counts as full for any upload
    floor = shutil.disk_usage(tmp_path).total
    full = live_server(tmp_path / "full", env={"VITAMIN_MIN_FREE_BYTES": str(floor)})
    try:
        pi = tmp_path / "pi"
        session_dir = make_session(pi, segments=2, frames=5, seed=19)
        before = {p.name: file_sha256(p) for p in session_dir.glob("segment_*.mcap")}
        report = upload_pending(pi, full.url, full.device_token, delete_confirmed=True)
        assert len(report.errors) == 1 and "507" in report.errors[0]
        assert "HTTP 507: the server's data disk has" in report.errors[0]
        assert "VITAMIN_MIN_FREE_BYTES" in report.errors[0]
        assert {p.name: file_sha256(p) for p in session_dir.glob("segment_*.mcap")} == before
        assert list((full.data_root / "uploads").iterdir()) == []
        with full.client() as c:
            assert c.get("/healthz").status_code == 200
    finally:
        full.proc.stop()


def test_racing_first_manifests_are_one_session(srv, tmp_path):
    """Four clients send a new session's first manifest at once: no 5xx, one session."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    session_dir = make_session(tmp_path, segments=1, frames=3, seed=23)
    sid, body = session_dir.name, _body(session_dir)
    barrier = threading.Barrier(4)

    def put(_: int) -> int:
        with srv.client(srv.device_token) as c:
            barrier.wait()
            return c.put(f"/api/v1/sessions/{sid}/manifest", content=body, headers=JSON)

    with ThreadPoolExecutor(4) as pool:
        answers = list(pool.map(put, range(4)))
    assert all(r.status_code in (200, 409) for r in answers), [r.text for r in answers]
    assert any(r.status_code == 200 for r in answers)
    with srv.client(srv.user_token) as c:
        assert [s["session_id"] for s in c.get("/api/v1/sessions").json()].count(sid) == 1
        assert read_manifest(srv.data_root / "sessions" / sid / "raw") == read_manifest(session_dir)
