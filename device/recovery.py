"""Finish sessions a crash or power cut left open (`ended_at` null).

Each segment cut short is salvaged (every complete chunk, then a valid summary; the
original kept as `.damaged`), the manifest gets the segments' SHA-256 and sizes, the
frame counts found on disk, an end time (the last message), and `end_reason:
"recovered"`. An episode the manifest shows open is closed: at its stop event where the
MCAP has one (the crash came before the manifest caught up), else at the end time, with a
stop event written into a closing segment of its own (an MCAP file cannot be appended to)
so the MCAP and the manifest tell the same story.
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
    segment_name,
    write_manifest,
)
from shared.mcapio import (
    SegmentWriter,
    file_sha256,
    read_episode_events,
    repair_segment,
    scan_segment,
    session_segments,
)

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
    repaired, counts = [], {}
    end_ns = ns_from_datetime(manifest.started_at)
    segments = session_segments(session_dir)
    for path in segments:
        if repair_segment(path) is not None:
            repaired.append(path.name)
        stats, _ = scan_segment(path)
        for topic, n in stats.per_topic.items():
            counts[topic] = counts.get(topic, 0) + n
        if stats.last_ns is not None:
            end_ns = max(end_ns, stats.last_ns)
    if manifest.ended_at is None:
        closing = _close(session_dir, manifest, segments, end_ns)
        if closing is not None:
            segments.append(closing)
    infos = [
        SegmentInfo(file=path.name, sha256=file_sha256(path), bytes=path.stat().st_size)
        for path in segments
    ]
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


def _close(
    session_dir: Path, manifest: SessionManifest, segments: list[Path], end_ns: int
) -> Path | None:
    """Close what the crash left open; returns the closing segment if one was written."""
    open_episodes = [e for e in manifest.episodes if e.stop_ns is None]
    stops = _stop_events(segments) if open_episodes else {}
    missing = [e.index for e in open_episodes if e.index not in stops]
    for episode in open_episodes:
        if episode.index in stops:
            episode.stop_ns = stops[episode.index]
        else:
            episode.stop_ns = max(end_ns, episode.start_ns)
            episode.stopped_by = "recovery"  # extra field: the stop press was never made
    for gap in manifest.gaps:
        if gap.stop_ns is None:
            gap.stop_ns = max(end_ns, gap.start_ns)
    manifest.ended_at = datetime_from_ns(end_ns)
    manifest.end_reason = "recovered"
    if not missing:
        return None
    last = int(segments[-1].stem.rsplit("_", 1)[1]) if segments else -1
    closing = session_dir / segment_name(last + 1)
    writer = SegmentWriter(closing)
    for index in missing:
        writer.write_episode_event(index, "stop", end_ns)
    writer.close()
    log.info("%s: stop of episode(s) %s written to %s", manifest.session_id, missing, closing.name)
    return closing


def _stop_events(segments: list[Path]) -> dict[int, int]:
    """Episode index -> time of its stop event, over the session's segments."""
    return {
        e.episode: e.log_time_ns
        for path in segments
        for e in read_episode_events(path)
        if e.event == "stop"
    }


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
