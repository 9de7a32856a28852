"""A processed session whose GoPro films the finger tags, for the tag-inpainting tests.

The GoPro (640x480, UMI-like fisheye) sees the sync screen in one phase and, after it,
UMI's finger tags (ids 0 and 1, 16 mm) on a grey background, closing and opening in
the episode. `process_session` runs the real gripper stage on it (its config under the
data root's `config/gripper/`), which keeps the tags' corners (`derived/gripper_tags.npz`);
the SLAM and filter outputs are then written as `synth.processed_session` writes them.
"""

from __future__ import annotations

import math
from pathlib import Path

from synth.gopro_session import SessionSpec, finger_scene, write_gripper_config
from synth.processed_session import ProcessedSession, build_processed_session

SIZE = (640, 480)
START_S = 5.0  # the episode, seconds after the session's start (after the sync phase)
STOP_S = 6.2


def build_tagged_session(root: Path, seed: int = 7) -> ProcessedSession:
    """Generate and process the session under `root/sessions/<id>` (its gripper config
    under `root/config/gripper/`); one valid episode of 72 frames."""
    root = Path(root)
    cam = write_gripper_config(root / "config" / "gripper", SIZE, range_m=(0.02, 0.08))
    spec = SessionSpec(
        seed=seed,
        duration_s=9.0,
        phase_s=4.0,
        end_phase=False,
        drift_ppm=40.0,
        gopro_delay_s=0.2,
        gopro_size=SIZE,
        episodes=((START_S, STOP_S),),
        scene=finger_scene(cam, lambda t_ns: 0.05 + 0.02 * math.sin(t_ns * 1e-9)),
    )
    return build_processed_session(root, spec, invalid=())
