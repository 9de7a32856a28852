"""Two grippers recorded at once, for the bimanual export's tests: a right and a left one,
each on its own Pi (device id), the left session started 0.8 s after the right, its GoPro
at another frame phase and drift, both looking along the table tag frame's +y with the
right gripper at x = +0.25 m and the left at x = -0.25 m.

Episodes on the shared clock (seconds after the right session's start): right 9.5-11.0,
13.0-15.5, 18.0-20.0 (invalid); left 9.8-11.3, 13.4-15.8, 20.6-22.1. So two demos overlap
(9.8-11.0 and 13.4-15.5), the right's last episode and the left's last overlap none, and
the left's SLAM loses `LEFT_LOST` inside the second demo. Between the sync phases each
GoPro films a grey ramp that changes from frame to frame (`right_scene`, `left_scene`), so
an image tells which GoPro and which frame it is.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from synth.processed_session import EXPORT_SPEC, Pose, ProcessedSession, build_processed_session


def ramp_level(t_ns: int) -> int:
    """A grey level that changes by 10 from one GoPro frame to the next (wraps every 0.3 s)."""
    return 40 + int(t_ns / 1e9 * 600) % 180


def right_scene(t_ns: int) -> np.ndarray:
    return np.full(EXPORT_SPEC.gopro_size[::-1], ramp_level(t_ns), np.uint8)


def left_scene(t_ns: int) -> np.ndarray:
    """The ramp above, its negative below: not the right GoPro's picture."""
    img = right_scene(t_ns)
    img[img.shape[0] // 2 :] = 255 - img[0, 0]
    return img


RIGHT, LEFT = "pi-right", "pi-left"
SPEC = dataclasses.replace(
    EXPORT_SPEC,
    episodes=((9.5, 11.0), (13.0, 15.5), (18.0, 20.0)),
    chapter_frames=800,  # both GoPros change chapter inside the second demo (at 14.85 s)
)
RIGHT_SPEC = dataclasses.replace(SPEC, device_id=RIGHT, scene=right_scene)
LEFT_SPEC = dataclasses.replace(
    SPEC,
    device_id=LEFT,
    scene=left_scene,
    start_offset_s=0.8,
    gopro_delay_s=0.705,  # its frames 5 ms (0.3 frame) after the right GoPro's
    drift_ppm=-30.0,
    episodes=((9.0, 10.5), (12.6, 15.0), (19.8, 21.3)),
)
LEFT_LOST = tuple(range(775, 791))  # left GoPro frames (14.43-14.70 s on the shared clock)
LOOK_ALONG_Y = Rotation.from_euler("x", -90, degrees=True)  # camera x: +x, y: -z, z: +y


def gripper_pose(x0: float) -> Pose:
    """A camera near x = `x0` looking along +y, wobbling, at GoPro time t."""

    def pose(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t_s, np.float64)
        pos = np.stack(
            [x0 + 0.05 * np.sin(0.9 * t), 0.3 + 0.1 * np.cos(0.7 * t), 0.2 + 0.03 * np.sin(t)],
            axis=1,
        )
        wobble = np.stack([0.1 * np.sin(t), 0.15 * np.cos(0.6 * t), 0.1 * np.sin(0.4 * t + x0)])
        rot = Rotation.from_rotvec(wobble.T) * LOOK_ALONG_Y
        return pos, rot.as_rotvec()

    return pose


def build_bimanual_pair(root: Path) -> tuple[ProcessedSession, ProcessedSession]:
    """The right and the left gripper's processed sessions under `root/sessions/`."""
    right = build_processed_session(root, RIGHT_SPEC, camera_pose=gripper_pose(0.25))
    left = build_processed_session(
        root, LEFT_SPEC, invalid=(), lost_frames=LEFT_LOST, camera_pose=gripper_pose(-0.25)
    )
    return right, left
