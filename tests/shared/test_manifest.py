"""The session manifest: validation, atomic writes, extra fields, published JSON Schema."""

from __future__ import annotations

import json
import os

import jsonschema_rs
import pytest
from pydantic import ValidationError
from typer.testing import CliRunner

from device.cli import app
from shared.manifest import (
    SessionManifest,
    StreamInfo,
    is_segment_name,
    is_session_id,
    manifest_json_schema,
    parse_manifest,
    read_manifest,
    segment_name,
    session_id_for,
    write_atomic,
    write_manifest,
)

EXAMPLE = {
    "format": "vitamin.session/1",
    "session_id": "pi-ab12-20261213T102105Z",
    "device_id": "pi-ab12",
    "started_at": "2026-12-13T10:21:05.123Z",
    "ended_at": "2026-12-13T10:41:00.456Z",
    "clock": {"realtime_minus_monotonic_ns": 1765620000000000000},
    "streams": [
        {
            "name": "sync",
            "topic": "/sync/image",
            "width": 640,
            "height": 480,
            "fps": 30,
            "exposure_us": 2000,
        },
        {
            "name": "tactile_left",
            "topic": "/tactile/left/image",
            "width": 640,
            "height": 480,
            "fps": 30,
        },
    ],
    "episodes": [{"index": 0, "start_ns": 1765620071000000000, "stop_ns": 1765620085000000000}],
    "segments": [{"file": "segment_0000.mcap", "sha256": "ab" * 32, "bytes": 123456789}],
    "firmware": {"board": "pi5"},
}


def test_design_example_parses_and_keeps_unknown_fields(tmp_path):
    manifest = parse_manifest(json.dumps(EXAMPLE).encode())
    assert manifest.streams[0].exposure_us == 2000 and manifest.episodes[0].stop_ns > 0
    write_manifest(tmp_path, manifest)
    again = read_manifest(tmp_path)
    assert again == manifest and again.model_extra == {"firmware": {"board": "pi5"}}


def test_what_timestamps_mark_old_manifests_and_defaults():
    """An old manifest (no `timestamp`, no `source`) keeps the aligner's old reading: start
    of exposure; a source kind's default applies when only `source` is given."""
    old = parse_manifest(json.dumps(EXAMPLE).encode()).streams[0]
    assert old.timestamp is None and old.timestamp_mark == "exposure_start"
    assert old.mid_exposure_offset_ns() == 1_000_000  # + half the 2 ms exposure
    base = {"name": "s", "topic": "/s", "width": 8, "height": 8, "fps": 30, "exposure_us": 2000}
    pi = StreamInfo(**base, source="picamera2")
    assert pi.timestamp_mark == "exposure_end" and pi.mid_exposure_offset_ns() == -1_000_000
    uvc = StreamInfo(**base, source="v4l2", latency_ns=3_000_000)
    assert uvc.timestamp_mark == "transfer_start"
    assert uvc.mid_exposure_offset_ns() == -1_000_000 - 3_000_000
    rolling = StreamInfo(**base, timestamp="readout_end", readout_us=10_000)
    assert rolling.mid_exposure_offset_ns() == -2_000_000 - 10_000_000 + 1_000_000 + 5_000_000
    assert StreamInfo(**base, source="picamera2", timestamp="exposure_start").timestamp_mark == (
        "exposure_start"
    )  # the manifest's own word wins
    with pytest.raises(ValidationError):
        StreamInfo(**base, timestamp="whenever")


@pytest.mark.parametrize(
    "change",
    [
        {"session_id": "../escape"},
        {"format": "vitamin.session/2"},
        {"segments": [{"file": "../x.mcap", "sha256": "ab" * 32, "bytes": 1}]},
        {"segments": [{"file": "segment_0000.mcap", "sha256": "XYZ", "bytes": 1}]},
        {"streams": [{"name": "sync", "topic": "/sync/image", "width": 0, "height": 1, "fps": 30}]},
    ],
)
def test_invalid_manifests_are_rejected(change):
    with pytest.raises(ValidationError):
        SessionManifest.model_validate({**EXAMPLE, **change})


def test_not_json_is_a_value_error():
    with pytest.raises(ValueError, match="not valid JSON"):
        parse_manifest(b"{ broken")


def test_atomic_write_leaves_old_or_new(tmp_path, monkeypatch):
    path = tmp_path / "session.json"
    write_atomic(path, b"old")

    def crash(*_args):
        raise OSError("power cut")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError):
        write_atomic(path, b"new")
    assert path.read_bytes() == b"old"  # the crash left the old file whole
    monkeypatch.undo()
    write_atomic(path, b"new")
    assert path.read_bytes() == b"new"


def test_names():
    assert segment_name(7) == "segment_0007.mcap" and is_segment_name("segment_0007.mcap")
    assert not is_segment_name("segment_7.mcap") and not is_session_id("a/b")
    from datetime import UTC, datetime

    sid = session_id_for("pi-ab12", datetime(2026, 12, 13, 10, 21, 5, tzinfo=UTC))
    assert sid == "pi-ab12-20261213T102105Z" and is_session_id(sid)


def test_published_json_schema_validates_manifests():
    schema = manifest_json_schema()
    validator = jsonschema_rs.validator_for(schema)
    assert validator.is_valid(EXAMPLE)
    assert not validator.is_valid({**EXAMPLE, "session_id": "../escape"})
    assert not validator.is_valid({k: v for k, v in EXAMPLE.items() if k != "device_id"})
    result = CliRunner().invoke(app, ["schema"])  # `vitamin-device schema` prints the same
    assert result.exit_code == 0 and json.loads(result.stdout) == schema
