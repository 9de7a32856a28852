"""GoPro files: metadata from the real HERO5 clip, chapters in order, uploads by tus."""

from __future__ import annotations

import shutil

import pytest
from tusclient.client import TusClient
from tusclient.exceptions import TusCommunicationError

from device.uploader import upload_pending
from server.gopro import NotAVideoError, group_recordings, read_metadata
from shared.mcapio import file_sha256
from synth.live import make_session


def test_metadata_of_a_real_hero5_clip(shared_data):
    meta = read_metadata(shared_data / "gopro" / "karma_hero5.mp4")
    assert "HERO5 Black" in meta.model
    assert meta.firmware == "HD5.02.02.00.00"
    assert meta.creation_time.startswith("2017-04-17T19:27:57")
    assert meta.timecode == "19:26:48:04"
    assert (meta.width, meta.height) == (854, 480)
    assert meta.fps == pytest.approx(30000 / 1001)
    assert meta.duration_s == pytest.approx(13.0, abs=0.1)
    assert meta.has_telemetry


def test_not_a_video(tmp_path):
    bad = tmp_path / "GOPR0001.MP4"
    bad.write_bytes(b"not a video at all" * 100)
    with pytest.raises(NotAVideoError, match="not a video"):
        read_metadata(bad)


def test_chapters_grouped_in_order(tmp_path):
    names = ["GX020007.MP4", "GX010007.MP4", "GX010008.MP4", "GP010003.MP4", "GOPR0003.MP4"]
    groups = group_recordings(tmp_path / n for n in names)
    assert [[p.name for p in g] for g in groups] == [
        ["GOPR0003.MP4", "GP010003.MP4"],
        ["GX010007.MP4", "GX020007.MP4"],
        ["GX010008.MP4"],
    ]


def _tus_upload(srv, sid, path, name):
    client = TusClient(
        f"{srv.url}/api/v1/uploads", headers={"Authorization": f"Bearer {srv.user_token}"}
    )
    uploader = client.uploader(str(path), chunk_size=1 << 20,
                               metadata={"session_id": sid, "filename": name})  # fmt: skip
    uploader.upload()


def test_gopro_upload_queues_processing_and_is_not_duplicated(server, tmp_path, shared_data):
    pi = tmp_path / "pi"
    session_dir = make_session(pi, segments=1, frames=10, seed=31)
    sid = session_dir.name
    assert upload_pending(pi, server.url, server.device_token).errors == []
    server.wait_for(
        lambda: (
            server.client(server.user_token).get(f"/api/v1/sessions/{sid}").json()["status"]
            == "verified"
        ),
        what="verified",
    )
    clip = shared_data / "gopro" / "karma_hero5.mp4"
    second = tmp_path / "GP010001.MP4"
    shutil.copy(clip, second)
    _tus_upload(server, sid, second, "GP010001.MP4")
    _tus_upload(server, sid, clip, "GOPR0001.MP4")
    _tus_upload(server, sid, clip, "GOPR0001.MP4")  # same bytes again: a no-op

    with server.client(server.user_token) as c:
        view = c.get(f"/api/v1/sessions/{sid}").json()
    gopro = [f for f in view["files"] if f["kind"] == "gopro"]
    assert sorted(f["name"] for f in gopro) == ["GOPR0001.MP4", "GP010001.MP4"]
    assert all("HERO5 Black" in f["meta"]["model"] for f in gopro)
    stored = server.data_root / "sessions" / sid / "raw" / "gopro"
    assert sorted(p.name for p in stored.iterdir()) == ["GOPR0001.MP4", "GP010001.MP4"]
    assert file_sha256(stored / "GOPR0001.MP4") == file_sha256(clip)
    process_jobs = [j for j in view["jobs"] if j["kind"] == "process"]
    assert process_jobs  # queued when a GoPro file arrived at a verified session
    latest_file = max(f["accepted_at"] for f in gopro)
    # some processing starts (or started) after the last chapter arrived: it sees them all
    assert any(j["started_at"] is None or j["started_at"] >= latest_file for j in process_jobs)

    other = tmp_path / "other.mp4"
    other.write_bytes(clip.read_bytes()[:-1000] + b"\0" * 1000)
    with pytest.raises(TusCommunicationError) as err:
        _tus_upload(server, sid, other, "GOPR0001.MP4")  # same name, other content
    assert err.value.status_code == 409

    page = server.client(server.user_token)
    page.cookies.set("vitamin_token", server.user_token)
    html = page.get(f"/sessions/{sid}").text
    assert "GOPR0001.MP4" in html and "HD5.02.02.00.00" in html and "19:26:48:04" in html
