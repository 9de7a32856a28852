"""Below the free-space floor the episode and session stop cleanly and the LED says so."""

from __future__ import annotations

import errno

import pytest

from device.controls import Pattern
from device.recorder import RecorderState
from shared.manifest import read_manifest
from shared.mcapio import file_sha256, is_complete, read_episode_events


def test_disk_full_stops_episode_and_session(make_config, rig_factory, wait_for):
    free = {"bytes": 50 << 30}
    config = make_config(
        thresholds={
            "free_space_floor": 1 << 30,
            "free_space_warn": 2 << 30,
            "disk_check_interval_s": 0.1,
        }
    )
    rig = rig_factory(config, disk_free=lambda _path: free["bytes"])
    rig.recorder.start()
    rig.press()
    wait_for(lambda: rig.recorder.state == RecorderState.SESSION, what="session")
    rig.press()
    wait_for(lambda: rig.recorder.state == RecorderState.EPISODE, what="episode")
    assert rig.controls.feedback.pattern == Pattern.RECORDING
    free["bytes"] = (3 << 30) // 2  # nearly full: warn
    wait_for(lambda: rig.controls.feedback.pattern == Pattern.DISK_LOW_RECORDING, what="warning")
    free["bytes"] = 100 << 20  # below the floor
    wait_for(lambda: rig.recorder.state == RecorderState.DISK_FULL, what="disk full")
    assert rig.controls.feedback.pattern == Pattern.DISK_FULL
    manifest = rig.recorder.finished[-1]
    session_dir = config.data_dir / manifest.session_id
    on_disk = read_manifest(session_dir)
    assert on_disk.end_reason == "disk_full" and on_disk.ended_at is not None
    assert on_disk.episodes[0].stop_ns is not None
    segment = session_dir / on_disk.segments[0].file
    assert is_complete(segment)
    assert [e.event for e in read_episode_events(segment)] == ["start", "stop"]
    # the LED pin really blinks the disk-full pattern
    wait_for(lambda: len(rig.led.states) > 6, what="LED blinking")
    assert {s.state for s in rig.led.states[-6:]} == {True, False}
    # a short press does not start a session on a full disk
    rig.press()
    wait_for(lambda: rig.recorder._commands.empty(), what="press handled")  # noqa: SLF001
    assert rig.recorder.session is None and rig.recorder.state == RecorderState.DISK_FULL


def test_floor_above_free_space_refuses_to_start(make_config, rig_factory, wait_for):
    config = make_config(
        start_session_at_boot=True, thresholds={"free_space_floor": 1 << 50}
    )  # 1 PiB: always "full"
    rig = rig_factory(config)
    rig.recorder.start()
    wait_for(lambda: rig.recorder.state == RecorderState.DISK_FULL, what="disk full")
    assert rig.recorder.session is None and not list(config.data_dir.glob("*/session.json"))
    assert rig.controls.feedback.pattern == Pattern.DISK_FULL


@pytest.mark.parametrize(
    ("error", "state", "pattern", "reason"),
    [
        (OSError(errno.EIO, "Input/output error"), RecorderState.ERROR, Pattern.ERROR, "error"),
        (
            OSError(errno.ENOSPC, "No space left"),
            RecorderState.DISK_FULL,
            Pattern.DISK_FULL,
            "disk_full",
        ),
    ],
)
def test_disk_errors_end_the_session_cleanly(
    make_config, rig_factory, wait_for, error, state, pattern, reason
):
    failing = {"on": False}

    def probe(_path):
        if failing["on"]:
            raise error
        return 50 << 30

    rig = rig_factory(make_config(thresholds={"disk_check_interval_s": 0.1}), disk_free=probe)
    rig.recorder.start()
    rig.press()
    wait_for(lambda: rig.frames("sync") > 5, what="frames")
    failing["on"] = True
    wait_for(lambda: rig.recorder.state == state, what=str(state))
    assert rig.controls.feedback.pattern == pattern
    manifest = rig.recorder.finished[-1]
    assert manifest.end_reason.startswith(reason) and manifest.ended_at is not None
    session_dir = rig.config.data_dir / manifest.session_id
    assert all(is_complete(session_dir / s.file) for s in read_manifest(session_dir).segments)
    failing["on"] = False
    rig.press()  # a short press tries again
    wait_for(lambda: rig.recorder.state == RecorderState.SESSION, what="new session")


@pytest.mark.parametrize("found_by", ["next flush", "session end"])
def test_failed_fsync_still_closes_and_hashes_the_segment(
    make_config, rig_factory, wait_for, monkeypatch, found_by
):
    """An fsync error of the background syncer ends the session; the open segment is still
    closed (footer written) and its SHA-256 recorded, instead of being left for recovery.
    The error is found by the writer's next flush, or by the close at the session's end."""
    import threading

    import device.writer

    real_fsync = device.writer.os.fsync
    injected = {"on": False, "count": 0}

    def fsync(fd):
        if injected["on"] and threading.current_thread().name.startswith("fsync"):
            injected["count"] += 1
            raise OSError(errno.EIO, "Input/output error (injected)")
        return real_fsync(fd)

    monkeypatch.setattr(device.writer.os, "fsync", fsync)
    interval = 0.05 if found_by == "next flush" else 1.0
    rig = rig_factory(make_config(thresholds={"flush_interval_s": interval}))
    rig.recorder.start()
    rig.press()
    wait_for(lambda: rig.frames("sync") > 5, what="frames")
    injected["on"] = True
    wait_for(lambda: injected["count"] > 0, what="an fsync to fail")
    if found_by == "session end":
        rig.recorder.shutdown()  # well before the next flush, 1 s later
    wait_for(lambda: rig.recorder.finished, what="the session to end")
    manifest = rig.recorder.finished[-1]
    expected_reason = "Input/output error" if found_by == "next flush" else "shutdown"
    assert expected_reason in manifest.end_reason
    session_dir = rig.config.data_dir / manifest.session_id
    stored = read_manifest(session_dir)
    on_disk = sorted(p.name for p in session_dir.glob("segment_*.mcap"))
    assert [s.file for s in stored.segments] == on_disk
    for seg in stored.segments:
        assert is_complete(session_dir / seg.file)
        assert seg.sha256 == file_sha256(session_dir / seg.file)
