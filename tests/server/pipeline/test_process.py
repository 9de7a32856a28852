"""process_session end to end: stages, episodes.json, frame tables, idempotency, refusal."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from server.pipeline.episodes import stream_times
from server.pipeline.process import ProcessingError, process_session, render_summary_text
from server.pipeline.video import frame_times, probe_chapters, session_gopro_files
from shared.manifest import read_manifest
from synth.gopro_session import write_gripper_config

MAX_ERROR_S = 0.003


@pytest.fixture(scope="module")
def processed(two_phase, tmp_path_factory):
    """A private copy of the two-phase session, processed once."""
    session_dir = tmp_path_factory.mktemp("proc") / "sessions" / two_phase.session.session_dir.name
    shutil.copytree(two_phase.session.session_dir / "raw", session_dir / "raw")
    progress: list[tuple[float, str]] = []
    summary = process_session(session_dir, lambda f, m: progress.append((f, m)))
    return session_dir, summary, progress


def test_first_run_runs_every_stage(processed):
    _, summary, progress = processed
    status = {r.name: r.status for r in summary.stages}
    assert status == {
        "sync": "ran",
        "imu": "skipped",
        "episodes": "ran",
        "gripper": "skipped",
        "slam": "skipped",
        "filter": "ran",
    }
    assert [f for f, _ in progress] == sorted(f for f, _ in progress)
    assert progress[-1][0] == 1.0
    text = render_summary_text(summary)
    assert "2 of 2 valid" in text and "drift" in text
    assert json.loads(summary.model_dump_json())["sync"]["drift_known"] is True


def test_episode_times_match_the_truth(processed, two_phase):
    session_dir, _, _ = processed
    truth = two_phase.session
    episodes = json.loads((session_dir / "derived" / "episodes.json").read_text())
    assert [e["index"] for e in episodes] == [0, 1]
    for e, (start_ns, stop_ns) in zip(episodes, truth.episode_ns, strict=True):
        assert (e["start_ns"], e["stop_ns"]) == (start_ns, stop_ns)
        true_start = (start_ns - truth.clock.offset_ns) / truth.clock.scale / 1e9
        true_stop = (stop_ns - truth.clock.offset_ns) / truth.clock.scale / 1e9
        assert abs(e["gopro_start_s"] - true_start) < MAX_ERROR_S
        assert abs(e["gopro_stop_s"] - true_stop) < MAX_ERROR_S
        assert e["valid"] and e["reason"] == ""


def test_frame_ranges_across_chapters(processed):
    session_dir, _, _ = processed
    raw = session_dir / "raw"
    chapters = probe_chapters(session_gopro_files(raw))
    assert len(chapters) == 2
    times = frame_times(chapters)
    episodes = json.loads((session_dir / "derived" / "episodes.json").read_text())
    second = episodes[1]
    # episode 1 crosses from chapter 1 into chapter 2
    assert [c["file"] for c in second["gopro_chapters"]] == [c.path.name for c in chapters]
    first, last = second["gopro_first_frame"], second["gopro_last_frame"]
    assert times[first] >= second["gopro_start_s"] > times[first - 1]
    assert times[last] <= second["gopro_stop_s"] < times[last + 1]
    covered = sum(c["last_frame"] - c["first_frame"] + 1 for c in second["gopro_chapters"])
    assert covered == last - first + 1
    assert second["gopro_chapters"][1]["first_frame"] == 0
    assert second["gopro_chapters"][0]["last_frame"] == chapters[0].frames - 1


def test_tactile_frames_matched_to_gopro_frames(processed):
    session_dir, _, _ = processed
    raw = session_dir / "raw"
    sync = json.loads((session_dir / "derived" / "sync.json").read_text())
    streams = stream_times(raw, {"tactile_left": "/tactile/left/image"})
    left = streams["tactile_left"]
    episode = json.loads((session_dir / "derived" / "episodes.json").read_text())[0]
    table = np.load(session_dir / "derived" / episode["frames_file"])
    n = episode["gopro_last_frame"] - episode["gopro_first_frame"] + 1
    assert len(table["gopro_frame"]) == n
    aligned = sync["offset_ns"] + sync["scale"] * table["gopro_t_s"] * 1e9
    assert np.all(np.abs(table["session_ns"] - aligned) < 1000)
    # brute force: the nearest tactile frame of every GoPro frame, mid-exposure to
    # mid-exposure (docs/contract.md, "Frame timestamps")
    stream = next(s for s in read_manifest(raw).streams if s.name == "tactile_left")
    middle = aligned + sync["gopro"]["exposure_s"] * 1e9 / 2
    left_mid = left.astype(np.float64) + stream.mid_exposure_offset_ns()
    brute = np.abs(left_mid[None, :] - middle[:, None]).argmin(axis=1)
    assert np.array_equal(table["tactile_left_index"], brute)
    dt = (left_mid[brute] - middle) / 1e6
    assert np.allclose(table["tactile_left_dt_ms"], dt, atol=1e-3)
    rng = episode["streams"]["tactile_left"]
    inside = (left >= episode["start_ns"]) & (left <= episode["stop_ns"])
    assert rng["frames"] == inside.sum()
    assert rng["first_frame"] == np.flatnonzero(inside)[0]


def test_second_run_skips_unchanged_stages_and_reruns_changed(processed):
    session_dir, first, _ = processed
    again = process_session(session_dir)
    assert {r.name: r.status for r in again.stages}["sync"] == "unchanged"
    assert {r.name: r.status for r in again.stages}["episodes"] == "unchanged"
    assert again.sync == first.sync
    segment = next((session_dir / "raw").glob("segment_*.mcap"))
    st = segment.stat()
    os.utime(segment, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    third = process_session(session_dir)
    status = {r.name: r.status for r in third.stages}
    assert status["sync"] == "ran" and status["episodes"] == "ran"
    assert third.sync == first.sync  # same inputs, same result: the stage is deterministic


def test_refusal_is_a_processing_error_and_keeps_raw(tmp_path, one_phase):
    session_dir = tmp_path / "sessions" / "s"
    shutil.copytree(one_phase.session.session_dir / "raw", session_dir / "raw")
    for clip in (session_dir / "raw" / "gopro").iterdir():
        clip.unlink()
    before = sorted(p.name for p in (session_dir / "raw").iterdir())
    with pytest.raises(ProcessingError, match="no GoPro video"):
        process_session(session_dir)
    assert sorted(p.name for p in (session_dir / "raw").iterdir()) == before
    assert not (session_dir / "derived" / "sync.json").exists()


def test_unreadable_manifest_is_a_processing_error(tmp_path):
    session_dir = tmp_path / "sessions" / "s"
    (session_dir / "raw").mkdir(parents=True)
    (session_dir / "raw" / "session.json").write_text("{not json")
    with pytest.raises(ProcessingError, match="not valid JSON"):
        process_session(session_dir)


def test_a_refused_rerun_leaves_no_stale_alignment(processed, tmp_path):
    session_dir, _, _ = processed
    copy = tmp_path / "sessions" / session_dir.name
    shutil.copytree(session_dir, copy)
    assert (copy / "derived" / "episodes.json").exists()
    for clip in (copy / "raw" / "gopro").iterdir():
        clip.write_bytes(b"not a video")  # the GoPro files changed and are unreadable now
    with pytest.raises(ProcessingError, match="not a readable video"):
        process_session(copy)
    clip = next((copy / "raw" / "gopro").iterdir())
    assert clip.read_bytes() == b"not a video"  # nothing of the input is touched
    # what was aligned with the old video is gone: no page shows it as current
    assert not (copy / "derived" / "sync.json").exists()
    assert not (copy / "derived" / "episodes.json").exists()
    assert not (copy / "derived" / "episodes").exists()


def test_gripper_stage_measures_the_episode_frames(processed, tmp_path, shared_data):
    session_dir, _, _ = processed
    copy = tmp_path / "sessions" / session_dir.name
    shutil.copytree(session_dir, copy)
    config = copy / "raw" / "gripper"
    config.mkdir()
    shutil.copy(shared_data / "umi" / "aruco_config.yaml", config / "aruco_config.yaml")
    shutil.copy(
        shared_data / "umi" / "gopro_intrinsics_2_7k.json", config / "gopro_intrinsics.json"
    )
    summary = process_session(copy)
    assert {r.name: r.status for r in summary.stages}["gripper"] == "ran"
    # only the episodes' frames are measured; the synthetic clip shows no finger markers
    assert summary.gripper.frames == sum(e.gopro_frames for e in summary.episodes)
    assert summary.gripper.detection_rate == 0.0
    assert "gripper width: detected in 0%" in render_summary_text(summary)
    again = process_session(copy)
    assert {r.name: r.status for r in again.stages}["gripper"] == "unchanged"


def test_gripper_config_of_the_data_root_is_an_input_of_the_stage(processed, tmp_path):
    session_dir, _, _ = processed
    copy = tmp_path / "root" / "sessions" / session_dir.name
    shutil.copytree(session_dir, copy)
    config = tmp_path / "root" / "config" / "gripper"
    write_gripper_config(config, (320, 240))
    summary = process_session(copy)
    assert {r.name: r.status for r in summary.stages}["gripper"] == "ran"
    assert summary.gripper.calibration_source == "calibration.mp4"
    stamps = json.loads((copy / "derived" / ".stamps.json").read_text())
    assert "../../config/gripper/aruco_config.yaml" in stamps["stages"]["gripper"]["inputs"]
    again = process_session(copy)
    assert {r.name: r.status for r in again.stages}["gripper"] == "unchanged"
    (config / "aruco_config.yaml").write_text(
        (config / "aruco_config.yaml").read_text().replace("0.016", "0.0165")
    )
    changed = process_session(copy)  # a new config is a new input: measured again
    assert {r.name: r.status for r in changed.stages}["gripper"] == "ran"


def test_a_refused_resync_removes_the_widths_measured_on_the_old_alignment(
    processed, tmp_path, shared_data
):
    """Issue 10: the gripper widths (and the filter verdicts) depend on the episode spans;
    a re-sync that is refused must not leave them behind."""
    session_dir, _, _ = processed
    copy = tmp_path / "sessions" / session_dir.name
    shutil.copytree(session_dir, copy)
    config = copy / "raw" / "gripper"
    config.mkdir()
    shutil.copy(shared_data / "umi" / "aruco_config.yaml", config / "aruco_config.yaml")
    shutil.copy(
        shared_data / "umi" / "gopro_intrinsics_2_7k.json", config / "gopro_intrinsics.json"
    )
    process_session(copy)
    derived = copy / "derived"
    assert (derived / "gripper_width.npz").exists() and (derived / "filter.json").exists()
    for clip in (copy / "raw" / "gopro").iterdir():
        clip.write_bytes(b"not a video")
    with pytest.raises(ProcessingError, match="not a readable video"):
        process_session(copy)
    assert not (derived / "gripper_width.npz").exists()
    assert not (derived / "gripper_width.json").exists()
    left = sorted(p.name for p in derived.iterdir())
    assert left == [".stamps.json", "process.json"], left
    assert json.loads((derived / ".stamps.json").read_text())["stages"] == {}
    report = {r["name"]: r for r in json.loads((derived / "process.json").read_text())["stages"]}
    assert report["gripper"]["status"] == "blocked"
    assert report["gripper"]["detail"].startswith("sync refused: ")
