"""The key names of the zarr exports (umi, pretrain): defined once, here.

The exports write them and the trainers (`server/trainers/dataset.py`) read them; this
module imports nothing heavy, so a trainer needs none of the export extra to use it. The
layout is in docs/exports.md; a bimanual export has robot1/camera1 beside robot0/camera0.
"""

from __future__ import annotations

DATASET_FILE = "dataset.zarr.zip"
EPISODE_ENDS = "episode_ends"  # meta/episode_ends
FUTURE_INDEX = "future_index"  # pre-training set: per step, the step `future_offset_s` later


def image_keys(camera: int = 0) -> dict[str, str]:
    """A camera's image keys by the export's camera names: the GoPro's, and ViTaMIn-B's
    names for the fingers' tactile images."""
    return {"gopro": f"camera{camera}_rgb", "tactile_left": f"camera{camera}_left_tactile",
            "tactile_right": f"camera{camera}_right_tactile"}  # fmt: skip


def robot_keys(robot: int = 0) -> dict[str, str]:
    """A robot's low-dimensional keys (UMI's names)."""
    r = f"robot{robot}"
    return {"eef_pos": f"{r}_eef_pos", "eef_rot": f"{r}_eef_rot_axis_angle",
            "gripper_width": f"{r}_gripper_width", "demo_start_pose": f"{r}_demo_start_pose",
            "demo_end_pose": f"{r}_demo_end_pose"}  # fmt: skip


RGB, LEFT_TACTILE, RIGHT_TACTILE = image_keys(0).values()
EEF_POS, EEF_ROT, GRIPPER_WIDTH, DEMO_START_POSE, DEMO_END_POSE = robot_keys(0).values()
IMAGE_KEYS = (RGB, LEFT_TACTILE, RIGHT_TACTILE)
UMI_KEYS = (*IMAGE_KEYS, EEF_POS, EEF_ROT, GRIPPER_WIDTH)
PRETRAIN_KEYS = (*IMAGE_KEYS, FUTURE_INDEX)
