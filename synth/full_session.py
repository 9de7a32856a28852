"""Sessions that every processing stage runs on (sync, imu, episodes, gripper, slam, filter),
for the processing benchmark (`bench/bench_scale.py --process`).

`processing_spec` is a `synth.gopro_session.SessionSpec` whose GoPro films the sync screen
in two phases and, between them, the textured room of `synth.slam_scene` (table tag
included) along a hand-held path, with the finger markers closing from 7.5 to 3 cm and
opening again in each episode. `write_processing_config` writes what a data root's
`config/` holds for the gripper and slam stages: UMI's gripper files with a calibration
clip, the SLAM settings for the clip's size and an ORB vocabulary (trained once by
`build_processing_vocabulary` on another room, then copied).

Specs that differ only in `device_id` give the same GoPro frames at the same times, so
one `processing_scene` (it keeps every frame it rendered) serves them all.
"""

from __future__ import annotations

import math
import shutil
from functools import lru_cache
from pathlib import Path

import yaml

from server.pipeline.gripper import Fisheye, fisheye_for
from synth.gopro_session import (
    SESSION_EPOCH_NS,
    SYNTHETIC_INTRINSICS,
    Scene,
    SessionSpec,
    finger_scene,
    write_gripper_config,
)
from synth.slam_scene import ScenePath, room_scene, vocabulary_images

SIZE = (640, 480)
OPEN_M, CLOSED_M = 0.075, 0.03
EPISODES_S = ((6.6, 10.4),)  # seconds after the session's start


def fisheye(size: tuple[int, int] = SIZE) -> Fisheye:
    return fisheye_for(SYNTHETIC_INTRINSICS, size)


def width_at(t_s: float, episodes_s: tuple[tuple[float, float], ...]) -> float:
    """The true gripper width (m) `t_s` after the session's start: open, closing to
    CLOSED_M mid-episode."""
    for a, b in episodes_s:
        if a <= t_s < b:
            return OPEN_M - (OPEN_M - CLOSED_M) * math.sin(math.pi * (t_s - a) / (b - a))
    return OPEN_M


def processing_scene(
    size: tuple[int, int] = SIZE,
    episodes_s: tuple[tuple[float, float], ...] = EPISODES_S,
    seed: int = 0,
) -> Scene:
    """The room with the fingers, as the GoPro of a session of `seed` sees it (every
    rendered frame kept: a 640x480 frame is 0.3 MB)."""
    start_ns = SESSION_EPOCH_NS + seed * 86_400_000_000_000
    cam = fisheye(size)
    fingers = finger_scene(cam, lambda t_ns: width_at((t_ns - start_ns) / 1e9, episodes_s))
    return lru_cache(maxsize=None)(room_scene(cam, start_ns, ScenePath(period_s=8.0), fingers))


def processing_spec(
    scene: Scene,
    device_id: str,
    *,
    size: tuple[int, int] = SIZE,
    duration_s: float = 17.0,
    phase_s: float = 5.5,
    episodes_s: tuple[tuple[float, float], ...] = EPISODES_S,
    seed: int = 0,
) -> SessionSpec:
    """A session of `duration_s` with sync phases of `phase_s` at both ends (starting 10.5 s
    apart at the defaults, so the drift is measured) and `scene` between them (4.4 s at
    the defaults). The synthetic clip has no GPMF telemetry: the imu stage skips."""
    return SessionSpec(
        seed=seed,
        duration_s=duration_s,
        phase_s=phase_s,
        drift_ppm=40.0,
        gopro_delay_s=0.2,
        gopro_size=size,
        episodes=episodes_s,
        device_id=device_id,
        scene=scene,
    )


def build_processing_vocabulary(out: Path, size: tuple[int, int] = SIZE) -> Path:
    """A small ORB vocabulary (k=10, L=6) trained on 12 frames of another room."""
    from server.pipeline.slam.vocab import build_vocabulary

    build_vocabulary(vocabulary_images(fisheye(size), n=12), out, n_features=1000)
    return out


def write_processing_config(
    config_dir: Path, vocabulary: Path, size: tuple[int, int] = SIZE
) -> Path:
    """`config_dir` (a data root's `config/`): gripper/ (UMI's files, a calibration clip
    from 2 to 8 cm), slam/slam.yaml (the clip's size) and slam/ORBvoc.txt (a copy)."""
    config_dir = Path(config_dir)
    write_gripper_config(config_dir / "gripper", size, range_m=(0.02, 0.08))
    slam = config_dir / "slam"
    slam.mkdir(parents=True, exist_ok=True)
    settings = {"settings": {"width": size[0], "height": size[1]}}
    (slam / "slam.yaml").write_text(yaml.safe_dump(settings))
    shutil.copyfile(vocabulary, slam / "ORBvoc.txt")
    return config_dir
