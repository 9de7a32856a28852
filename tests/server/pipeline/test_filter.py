"""The filter stage: each rule with an episode that breaks it and the reason it gives, the
thresholds file, statistics; and the stage in the graph on a processed session."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from server.pipeline.filter import FilterStats, run_filter
from server.pipeline.process import process_session
from server.pipeline.registry import STAGES
from server.pipeline.stage import StageContext, StageRefused
from synth.derived_files import (
    EpisodeSpec,
    write_camera_trajectory,
    write_episodes,
    write_gripper_detections,
    write_slam_json,
)

FPS = 59.94
GAP = np.full(100, 2.0)
GAP[20:30] = 18.5  # beyond half of the 33.3 ms tactile period: jitter, not a gap
GAP[[10, 50, 90]] = 26.0  # beyond 3/4 of it: a dropped frame
EPISODES = [
    EpisodeSpec(0, 120),  # valid
    EpisodeSpec(200, 100, aligned=False, reason="the GoPro video covers only part of it"),
    EpisodeSpec(400, 20),  # too short
    EpisodeSpec(500, 120),  # 11 frames lost
    EpisodeSpec(700, 65),  # 6 rows missing: 6 lost, 59 tracked
    EpisodeSpec(800, 100),  # unscaled
    EpisodeSpec(1000, 100),  # gripper seen on 40 %
    EpisodeSpec(1200, 100, tactile_dt_ms={"tactile_right": GAP}),
    EpisodeSpec(1400, 100, tactile_dt_ms={"tactile_left": None}),  # stream without frames
]
REASONS = [
    "",
    "alignment: the GoPro video covers only part of it",
    "too short: 20 frames (at least 24)",
    "SLAM lost 11 of 120 frames (at most 10)",
    "SLAM tracked 59 frames (at least 60)",
    "unscaled: no IMU, table tag or user scale for this episode",
    "gripper width detected on 40% of frames (at least 50%)",
    "tactile gap: 3 of 100 frames without a tactile frame near them, worst "
    "tactile_right (nearest frame > 25.0 ms) (at most 0)",
    "tactile gap: 100 of 100 frames without a tactile frame near them, worst "
    "tactile_left (nearest frame > 25.0 ms) (at most 0)",
]


@pytest.fixture
def session(tmp_path):
    session_dir = tmp_path / "root" / "sessions" / "s"
    write_episodes(session_dir, EPISODES, fps=FPS)
    derived = session_dir / "derived"
    write_camera_trajectory(
        derived / "slam" / "camera_trajectory.csv",
        1600,
        FPS,
        lost=range(510, 521),
        missing=range(700, 706),
    )
    write_slam_json(derived / "slam" / "slam.json", "imu", episodes={5: "none"})
    frames = np.concatenate([np.arange(e.first_frame, e.first_frame + e.frames) for e in EPISODES])
    detected = ~((frames >= 1040) & (frames < 1100))
    write_gripper_detections(derived / "gripper_width.npz", frames / FPS, detected)
    return session_dir


def test_each_rule_gives_its_reason_with_the_numbers(session):
    result = run_filter(StageContext(session))
    assert [v.reason for v in result.episodes] == REASONS
    assert [v.valid for v in result.episodes] == [True] + [False] * 8
    v = {e.index: e for e in result.episodes}
    assert (v[3].tracked_frames, v[3].lost_frames) == (109, 11)
    assert (v[4].tracked_frames, v[4].lost_frames) == (59, 6)
    assert v[6].gripper_detected_fraction == pytest.approx(0.4)
    assert v[7].tactile_gap_frames == 3 and v[0].tactile_gap_frames == 0
    assert (v[5].scale_source, v[0].scale_source) == ("none", "imu")
    lengths = [e.frames for e in EPISODES]
    assert result.stats == FilterStats(
        raw=9, valid=1, mean_length_frames=np.mean(lengths), mean_valid_length_frames=120
    )
    saved = json.loads((session / "derived" / "filter.json").read_text())
    assert saved["stats"]["valid"] == 1 and saved["thresholds"]["max_lost_frames"] == 10
    assert saved["thresholds_source"] == "defaults"


def test_thresholds_come_from_the_data_roots_filter_toml(session):
    config = session.parent.parent / "config" / "filter.toml"
    config.parent.mkdir()
    config.write_text("min_gripper_detected_fraction = 0.4\nmax_tactile_gap_frames = 3\n")
    result = run_filter(StageContext(session))
    assert [v.index for v in result.episodes if v.valid] == [0, 6, 7]
    assert result.thresholds_source == str(config)
    config.write_text("max_lost_frame = 3\n")  # a typo is an error, not a silent default
    with pytest.raises(StageRefused, match="filter.toml is not a usable filter config"):
        run_filter(StageContext(session))


def test_missing_slam_and_gripper_outputs_say_why(session):
    shutil.rmtree(session / "derived" / "slam")
    absent = {"slam": "was skipped: no ORB vocabulary"}
    first = run_filter(StageContext(session, absent=absent)).episodes[0]
    assert first.reason == "no SLAM trajectory: the slam stage was skipped: no ORB vocabulary"
    write_camera_trajectory(session / "derived" / "slam" / "camera_trajectory.csv", 1600, FPS)
    assert run_filter(StageContext(session)).episodes[0].reason == (
        "scale unknown: no slam/slam.json"
    )
    write_slam_json(session / "derived" / "slam" / "slam.json", "tag")
    (session / "derived" / "gripper_width.npz").unlink()
    absent = {"gripper": "was skipped: no gripper config"}
    assert run_filter(StageContext(session, absent=absent)).episodes[0].reason == (
        "no gripper width: the gripper stage was skipped: no gripper config"
    )


def test_unreadable_stage_outputs_refuse_with_the_file_and_the_fault(session):
    csv = session / "derived" / "slam" / "camera_trajectory.csv"
    csv.write_text("frame,t\n1,2\n")  # not UMI's columns
    with pytest.raises(StageRefused, match="camera_trajectory.csv is unreadable: .*no column"):
        run_filter(StageContext(session))
    write_camera_trajectory(csv, 1600, FPS)
    text = csv.read_text().splitlines()
    csv.write_text("\n".join([*text[:5], "7,0.1,2,False,False,x,0,0,0,0,0,1"]) + "\n")
    with pytest.raises(StageRefused, match="line 6: could not convert string to float: 'x'"):
        run_filter(StageContext(session))
    write_camera_trajectory(csv, 1600, FPS)
    np.savez(session / "derived" / "gripper_width.npz", t_s=np.zeros(3))  # no `detected`
    with pytest.raises(StageRefused, match="gripper_width.npz is unreadable"):
        run_filter(StageContext(session))


def test_stats_sum_over_sessions():
    a = FilterStats(raw=4, valid=2, mean_length_frames=100, mean_valid_length_frames=150)
    b = FilterStats(raw=1, valid=1, mean_length_frames=50, mean_valid_length_frames=50)
    total = FilterStats.total([a, b])
    assert (total.raw, total.valid) == (5, 3)
    assert total.mean_length_frames == pytest.approx(90)
    assert total.mean_valid_length_frames == pytest.approx(350 / 3)


# --- in the graph, on a processed session ------------------------------------------------

# SLAM itself is tested with the slam stage; here its outputs are given, so it is left out.
WITHOUT_SLAM = [s for s in STAGES if s.name != "slam"]


@pytest.fixture(scope="module")
def processed(two_phase, tmp_path_factory):
    root = tmp_path_factory.mktemp("filter") / "root"
    session_dir = root / "sessions" / two_phase.session.session_dir.name
    shutil.copytree(two_phase.session.session_dir / "raw", session_dir / "raw")
    process_session(session_dir, stages=WITHOUT_SLAM)
    return session_dir


def test_filter_in_the_graph_reruns_when_the_trajectory_changes(processed, tmp_path):
    copy = tmp_path / "root" / "sessions" / processed.name
    shutil.copytree(processed, copy)
    episodes = json.loads((copy / "derived" / "episodes.json").read_text())
    last = max(e["gopro_last_frame"] for e in episodes)
    csv = write_camera_trajectory(copy / "derived" / "slam" / "camera_trajectory.csv", last + 1)
    write_slam_json(copy / "derived" / "slam" / "slam.json", "imu")
    summary = process_session(copy, stages=WITHOUT_SLAM)
    status = {r.name: r.status for r in summary.stages}
    assert status == {
        "sync": "unchanged",
        "imu": "skipped",
        "episodes": "unchanged",
        "gripper": "skipped",
        "filter": "ran",
    }
    # the synthetic session has no gripper config: the rule says so, with the stage's reason
    reasons = {v.reason for v in summary.filter.episodes}
    assert reasons == {
        "no gripper width: the gripper stage was skipped: no gripper config "
        "(raw/gripper/ or <data root>/config/gripper/)"
    }
    assert summary.filter.stats.raw == 2 and summary.filter.stats.valid == 0
    assert {r.name: r.status for r in process_session(copy, stages=WITHOUT_SLAM).stages}[
        "filter"
    ] == "unchanged"
    st = csv.stat()
    os.utime(csv, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    again = process_session(copy, stages=WITHOUT_SLAM)
    assert {r.name: r.status for r in again.stages}["filter"] == "ran"


def _cli(root, *args):
    cmd = [sys.executable, "-m", "server.cli", "process", *args, "--data", str(root)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


def test_cli_stage_force_and_json(processed, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(processed, root / "sessions" / processed.name)
    sid = processed.name
    r = _cli(root, sid, "--stage", "episodes", "--force", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert {s["name"]: s["status"] for s in out["stages"]} == {
        "sync": "unchanged",
        "episodes": "ran",
    }
    r = _cli(root, sid, "--stage", "filter", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert {s["name"]: s["status"] for s in out["stages"]}["filter"] == "ran"  # episodes reran
    assert out["filter"]["stats"]["raw"] == 2
    r = _cli(root, sid, "--stage", "nope")
    assert r.returncode == 1
    assert r.stderr.strip().splitlines()[-1].startswith("error: no stage 'nope'; the stages are")
