"""The names of the processing outputs under `sessions/<id>/derived/` (docs/contract.md,
"Processing outputs"). Every module that reads or writes a derived file takes its name
from here."""

from __future__ import annotations

STAMPS = ".stamps.json"
INDEX_JSON = "index.json"  # ingest: what the session holds
SYNC_JSON = "sync.json"
EPISODES_JSON = "episodes.json"
EPISODE_FRAMES_DIR = "episodes"  # episodes/episode_NNNN.frames.npz
IMU_NPZ = "gopro_imu.npz"
IMU_JSON = "gopro_imu.json"
GRIPPER_WIDTH_NPZ = "gripper_width.npz"
GRIPPER_WIDTH_JSON = "gripper_width.json"
SLAM_DIR = "slam"
SLAM_TRAJECTORY_CSV = "slam/camera_trajectory.csv"  # UMI's columns, one row per GoPro frame
SLAM_TRAJECTORY_TUM = "slam/camera_trajectory.tum"
SLAM_JSON = "slam/slam.json"
SLAM_ATLAS = "slam/map_atlas.osa"
FILTER_JSON = "filter.json"
