"""Finish sessions a crash or power cut left open (`ended_at` null).

Each segment cut short is salvaged (every complete chunk, then a valid summary; the
original kept as `.damaged`), the manifest gets the segments' SHA-256 and sizes, the
frame counts found on disk, an end time (the last message), and `end_reason:
"recovered"`; an episode left open is closed at that time.
"""

from __future__ import annotations

import logging
from pathlib import Path

from pydantic import BaseModel, ValidationError

from shared.clock import datetime_from_ns, ns_from_datetime
from shared.manifest import (
    MANIFEST_NAME,
    SegmentInfo,
    SessionManifest,
    read_manifest,
    write_manifest,
)
from shared.mcapio import file_sha256, repair_segment, scan_segment, session_segments

log = logging.getLogger("vitamin.recovery")


class RecoveryReport(BaseModel):
    session_id: str
    session_dir: str
    repaired: list[str]  # segments that were cut short
    segments: int
    frames: dict[str, int]  # per stream, as found on disk
    end_reason: str | None


def unfinished_sessions(data_dir: Path) -> list[Path]:
    """Session folders under `data_dir` whose manifest has no `ended_at`."""
    found = []
    for manifest_path in sorted(Path(data_dir).glob(f"*/{MANIFEST_NAME}")):
        try:
            manifest = read_manifest(manifest_path.parent)
        except (ValueError, ValidationError, OSError) as exc:
            log.error("%s: unreadable manifest, left alone: %s", manifest_path.parent.name, exc)
            continue
        if manifest.ended_at is None:
            found.append(manifest_path.parent)
    return found


def recover_session(session_dir: Path) -> RecoveryReport:
    """Repair and close one session; raises SegmentError for a file that is not MCAP."""
    session_dir = Path(session_dir)
    manifest = read_manifest(session_dir)
    repaired, infos, counts = [], [], {}
    end_ns = ns_from_datetime(manifest.started_at)
    for path in session_segments(session_dir):
        if repair_segment(path) is not None:
            repaired.append(path.name)
        stats, _ = scan_segment(path)
        for topic, n in stats.per_topic.items():
            counts[topic] = counts.get(topic, 0) + n
        if stats.last_ns is not None:
            end_ns = max(end_ns, stats.last_ns)
        infos.append(
            SegmentInfo(file=path.name, sha256=file_sha256(path), bytes=path.stat().st_size)
        )
    if manifest.ended_at is None:
        _close(manifest, end_ns)
    manifest.segments = infos
    for stream in manifest.streams:
        stream.frames = counts.get(stream.topic, 0)
    write_manifest(session_dir, manifest)
    return RecoveryReport(
        session_id=manifest.session_id,
        session_dir=str(session_dir),
        repaired=repaired,
        segments=len(infos),
        frames={s.name: s.frames for s in manifest.streams},
        end_reason=manifest.end_reason,
    )


def _close(manifest: SessionManifest, end_ns: int) -> None:
    for episode in manifest.episodes:
        if episode.stop_ns is None:
            episode.stop_ns = max(end_ns, episode.start_ns)
            episode.stopped_by = "recovery"  # extra field: the stop press was never made
    for gap in manifest.gaps:
        if gap.stop_ns is None:
            gap.stop_ns = max(end_ns, gap.start_ns)
    manifest.ended_at = datetime_from_ns(end_ns)
    manifest.end_reason = "recovered"


def recover_all(data_dir: Path) -> list[RecoveryReport]:
    """Recover every unfinished session; a session that fails is logged and left as it is."""
    reports = []
    for session_dir in unfinished_sessions(data_dir):
        try:
            report = recover_session(session_dir)
        except (ValueError, ValidationError, OSError) as exc:
            log.error("%s: recovery failed, left as it is: %s", session_dir.name, exc)
            continue
        log.info(
            "%s: recovered (%d segment(s), %d repaired, frames %s)",
            report.session_id,
            report.segments,
            len(report.repaired),
            report.frames,
        )
        reports.append(report)
    return reports
