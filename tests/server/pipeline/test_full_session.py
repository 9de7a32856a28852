"""`synth.full_session`, the builder of the processing benchmark's sessions: the data root's
config is what the gripper and slam stages look for, and the GoPro's scene shows the
fingers at the width the session's truth gives."""

from __future__ import annotations

from server.pipeline.gripper import (
    _detector,
    calibration,
    find_config,
    load_config,
    marker_positions,
    width_of,
)
from server.pipeline.slam.config import find_vocabulary
from server.pipeline.slam.config import load_config as load_slam_config
from synth.full_session import (
    CLOSED_M,
    EPISODES_S,
    OPEN_M,
    SIZE,
    fisheye,
    processing_scene,
    width_at,
    write_processing_config,
)
from synth.gopro_session import SESSION_EPOCH_NS


def test_the_data_roots_config_is_found_by_the_stages(tmp_path):
    vocab = tmp_path / "vocab.txt"
    vocab.write_text("10 6 0 0")
    root = tmp_path / "root"
    write_processing_config(root / "config", vocab)
    session = root / "sessions" / "s"
    (session / "raw").mkdir(parents=True)
    gripper = find_config(session)
    assert gripper is not None and gripper.directory == root / "config" / "gripper"
    rng, source = calibration(gripper)
    assert source == "calibration.mp4"
    assert abs(rng.min_width - 0.02) < 0.002 and abs(rng.max_width - 0.08) < 0.002, rng
    cfg, path = load_slam_config(session)
    assert path == root / "config" / "slam" / "slam.yaml"
    assert (cfg.settings.width, cfg.settings.height) == SIZE
    assert find_vocabulary(root).read_text() == "10 6 0 0"


def test_the_scene_shows_the_fingers_at_the_true_width(tmp_path):
    vocab = tmp_path / "vocab.txt"
    vocab.write_text("")
    gripper = load_config(write_processing_config(tmp_path / "config", vocab) / "gripper")
    scene = processing_scene()
    ((a, b),) = EPISODES_S
    for t_s, want in ((a - 0.5, OPEN_M), ((a + b) / 2, CLOSED_M)):
        assert width_at(t_s, EPISODES_S) == want
        gray = scene(SESSION_EPOCH_NS + round(t_s * 1e9))
        assert gray.shape == SIZE[::-1]
        tags = marker_positions(gray, _detector(gripper), gripper, fisheye())
        width, seen = width_of(tags, gripper)
        assert seen == 2 and abs(width - want) < 0.003, (t_s, width, seen)
