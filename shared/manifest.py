"""The session manifest `session.json` (docs/contract.md, "Manifest").

Readers ignore fields they don't know (`extra="allow"`), so a newer recorder's manifest
still loads in an older server and keeps its extra fields when rewritten.
"""

from __future__ import annotations

import json
import os
import re
from datetime import datetime
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

FORMAT = "vitamin.session/1"
MANIFEST_NAME = "session.json"

# Names that end up as path components: no separators, no leading dot, bounded length.
SAFE_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$"
SESSION_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_-]{0,95}$"
SEGMENT_NAME_PATTERN = r"^segment_[0-9]{4}\.mcap$"

DeviceId = Annotated[str, StringConstraints(pattern=SAFE_NAME_PATTERN)]
SessionId = Annotated[str, StringConstraints(pattern=SESSION_ID_PATTERN)]
SegmentName = Annotated[str, StringConstraints(pattern=SEGMENT_NAME_PATTERN)]
Sha256Hex = Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{64}$")]


class _Open(BaseModel):
    model_config = ConfigDict(extra="allow")


class StreamInfo(_Open):
    name: Annotated[str, StringConstraints(pattern=SAFE_NAME_PATTERN)]
    topic: Annotated[str, StringConstraints(pattern=r"^/[A-Za-z0-9_/]{1,127}$")]
    width: int = Field(gt=0, le=16384)
    height: int = Field(gt=0, le=16384)
    fps: float = Field(gt=0, le=1000)
    exposure_us: int | None = Field(default=None, gt=0)
    frames: int = Field(default=0, ge=0, description="frames written so far")
    drops: int = Field(default=0, ge=0, description="frames lost (sequence gaps, full queues)")


class ClockInfo(_Open):
    realtime_minus_monotonic_ns: int


class Episode(_Open):
    index: int = Field(ge=0)
    start_ns: int
    stop_ns: int | None = None


class SegmentInfo(_Open):
    file: SegmentName
    sha256: Sha256Hex
    bytes: int = Field(ge=0)


class StreamGap(_Open):
    """A stretch with no frames from one stream (camera unplugged, driver error)."""

    stream: str
    start_ns: int
    stop_ns: int | None = None
    reason: str


class SessionManifest(_Open):
    format: Literal["vitamin.session/1"] = FORMAT
    session_id: SessionId
    device_id: DeviceId
    started_at: datetime
    ended_at: datetime | None = None
    clock: ClockInfo
    streams: list[StreamInfo] = Field(default_factory=list, max_length=32)
    episodes: list[Episode] = Field(default_factory=list, max_length=100_000)
    segments: list[SegmentInfo] = Field(default_factory=list, max_length=100_000)
    gaps: list[StreamGap] = Field(default_factory=list)
    end_reason: str | None = None
    software_version: str | None = None


def session_id_for(device_id: str, started_at: datetime) -> str:
    """`pi-ab12` + 2026-12-13 10:21:05 UTC -> `pi-ab12-20261213T102105Z`."""
    return f"{device_id}-{started_at.strftime('%Y%m%dT%H%M%SZ')}"


def segment_name(index: int) -> str:
    return f"segment_{index:04d}.mcap"


def is_segment_name(name: str) -> bool:
    return re.fullmatch(SEGMENT_NAME_PATTERN, name) is not None


def is_session_id(name: str) -> bool:
    return re.fullmatch(SESSION_ID_PATTERN, name) is not None


def manifest_json_schema() -> dict:
    return SessionManifest.model_json_schema()


def write_atomic(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that a crash leaves either the old or the new file."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a failed write leaves the old file and nothing beside it
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def write_manifest(session_dir: Path, manifest: SessionManifest) -> Path:
    path = Path(session_dir) / MANIFEST_NAME
    write_atomic(path, manifest.model_dump_json(indent=2).encode())
    return path


def read_manifest(session_dir: Path) -> SessionManifest:
    """Load `session_dir/session.json`; raises pydantic.ValidationError or ValueError."""
    path = Path(session_dir) / MANIFEST_NAME
    return parse_manifest(path.read_bytes())


def parse_manifest(data: bytes) -> SessionManifest:
    try:
        obj = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"session.json is not valid JSON: {exc}") from exc
    return SessionManifest.model_validate(obj)
