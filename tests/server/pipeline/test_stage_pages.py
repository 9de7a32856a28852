"""The session page shows the stage report, the filter statistics and verdicts and the SLAM
trajectory; the sessions list sums the statistics (a real server, real derived files)."""

from __future__ import annotations

import re
import shutil

import numpy as np

from device.uploader import upload_pending
from server.pipeline.derived import save_model
from server.pipeline.filter import run_filter
from server.pipeline.process import ProcessSummary, StageReport
from server.pipeline.stage import StageContext
from synth.derived_files import (
    EpisodeSpec,
    write_camera_trajectory,
    write_episodes,
    write_gripper_detections,
    write_slam_json,
)
from synth.live import make_session

FPS = 59.94
SPECS = [EpisodeSpec(0, 120), EpisodeSpec(300, 120), EpisodeSpec(600, 20)]


def _judged(tmp_path):
    """Derived files of a session with three episodes: valid, lost, too short."""
    session = tmp_path / "judged" / "sessions" / "s"
    write_episodes(session, SPECS, fps=FPS)
    derived = session / "derived"
    write_camera_trajectory(
        derived / "slam" / "camera_trajectory.csv", 700, FPS, lost=range(320, 340)
    )
    write_slam_json(derived / "slam" / "slam.json", "tag")
    frames = np.concatenate([np.arange(s.first_frame, s.first_frame + s.frames) for s in SPECS])
    write_gripper_detections(derived / "gripper_width.npz", frames / FPS, np.ones(len(frames)))
    run_filter(StageContext(session))
    save_model(
        derived / "process.json",
        ProcessSummary(
            session_id="s",
            stages=[
                StageReport(name="sync", status="unchanged"),
                StageReport(name="gripper", status="skipped", detail="no gripper config"),
                StageReport(name="filter", status="ran", detail="1 of 3 valid", seconds=0.25),
            ],
            sync=None,
            episodes=[],
            imu=None,
            gripper=None,
            filter=None,
        ),
    )
    return derived


def _upload(server, tmp_path, seed):
    pi = tmp_path / f"pi{seed}"
    sid = make_session(pi, segments=1, frames=5, seed=seed).name
    assert upload_pending(pi, server.url, server.device_token).errors == []
    return sid


def test_session_page_shows_stages_statistics_verdicts_and_trajectory(server, tmp_path):
    sid = _upload(server, tmp_path, 81)
    derived = server.data_root / "sessions" / sid / "derived"
    shutil.copytree(_judged(tmp_path), derived, dirs_exist_ok=True)
    with server.client() as c:
        c.cookies.set("vitamin_token", server.user_token)
        html = c.get(f"/sessions/{sid}").text
    stats = re.search(r'<dl class="facts" id="filter-stats">(.*?)</dl>', html, re.S).group(1)
    assert '<dd class="raw">3</dd>' in stats and '<dd class="valid">1</dd>' in stats
    assert "86.7 frames (valid: 120.0 frames)" in stats  # (120 + 120 + 20) / 3
    rows = re.findall(r'<tr data-episode="(\d+)">(.*?)</tr>', html, re.S)
    why = {int(i): re.search(r'class="why">(.*?)</td>', r).group(1) for i, r in rows}
    assert why == {
        0: "",
        1: "SLAM lost 20 of 120 frames (at most 10)",
        2: "too short: 20 frames (at least 24)",
    }
    assert 'class="verdict valid">valid' in rows[0][1]
    assert "100 / 20" in rows[1][1]  # tracked / lost
    # the trajectory: top view and height over time, lost stretch and episodes marked
    assert "SLAM camera trajectory: 680 of 700 rows tracked" in html
    assert 'aria-label="top view (y m)"' in html and 'aria-label="height z m"' in html
    assert html.count('fill="#d62728" fill-opacity') == 1  # one lost stretch
    assert html.count('fill="#2ca02c" fill-opacity') == 1  # one valid episode
    assert html.count('fill="#ff7f0e" fill-opacity') == 2
    stages = dict(re.findall(r'<tr data-stage="(\w+)">.*?class="stage-status (\w+)"', html, re.S))
    assert stages == {"sync": "unchanged", "gripper": "skipped", "filter": "ran"}
    assert "no gripper config" in html and "0.25" in html


def test_sessions_list_sums_the_statistics(server, tmp_path):
    judged = _judged(tmp_path)
    sids = [_upload(server, tmp_path, seed) for seed in (82, 83)]
    for sid in sids:
        shutil.copytree(judged, server.data_root / "sessions" / sid / "derived", dirs_exist_ok=True)
    with server.client() as c:
        c.cookies.set("vitamin_token", server.user_token)
        html = c.get("/").text
    total = re.search(r'<tr id="sessions-total">(.*?)</tr>', html, re.S).group(1)
    # at least these two sessions (the module's server may hold the other test's too)
    raw = int(re.search(r'class="raw">(\d+)<', total).group(1))
    valid = int(re.search(r'class="valid">(\d+)<', total).group(1))
    assert raw % 3 == 0 and raw >= 6 and valid == raw // 3
    assert '<td class="mean-length">86.7</td>' in total
    for sid in sids:
        row = re.search(rf"{sid}</a></td>(.*?)</tr>", html, re.S).group(1)
        assert '<td class="raw">3</td><td class="valid">1</td>' in row
