"""The key names of the zarr exports (umi, pretrain): defined once, here.

The exports write them and the trainers (`server/trainers/dataset.py`) read them; this
module imports nothing heavy, so a trainer needs none of the export extra to use it. The
layout is in docs/exports.md.
"""

from __future__ import annotations

DATASET_FILE = "dataset.zarr.zip"
EPISODE_ENDS = "episode_ends"  # meta/episode_ends

# camera0's images: the GoPro's, and ViTaMIn-B's names for the fingers' tactile images
RGB = "camera0_rgb"
LEFT_TACTILE = "camera0_left_tactile"
RIGHT_TACTILE = "camera0_right_tactile"
# robot0's low-dimensional arrays (UMI's names)
EEF_POS = "robot0_eef_pos"
EEF_ROT = "robot0_eef_rot_axis_angle"
GRIPPER_WIDTH = "robot0_gripper_width"
DEMO_START_POSE = "robot0_demo_start_pose"
DEMO_END_POSE = "robot0_demo_end_pose"
FUTURE_INDEX = "future_index"  # pre-training set: per step, the step `future_offset_s` later

# the export's camera names (plan.TACTILE's finger names) -> their image keys
IMAGE_KEY_OF = {"gopro": RGB, "tactile_left": LEFT_TACTILE, "tactile_right": RIGHT_TACTILE}
IMAGE_KEYS = (RGB, LEFT_TACTILE, RIGHT_TACTILE)
UMI_KEYS = (*IMAGE_KEYS, EEF_POS, EEF_ROT, GRIPPER_WIDTH)
PRETRAIN_KEYS = (*IMAGE_KEYS, FUTURE_INDEX)
