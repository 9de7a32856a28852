"""What an export format declares, and the options every format takes."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, Field, conint

Side = conint(ge=16, le=4096)

if TYPE_CHECKING:
    from server.exports.plan import ExportPlan

Progress = Callable[[float, str], None]
EpisodeChoice = Literal["valid", "all"]
# What a format may need from a session beyond sync + episodes: the SLAM trajectory, the
# filter's verdicts, the gripper widths.
Need = Literal["slam", "filter", "gripper"]


class ExportOptions(BaseModel):
    image_size: tuple[Side, Side] = Field((224, 224), description="GoPro images (width, height)")
    tactile_size: tuple[Side, Side] = Field((224, 224), description="tactile images")
    compression_level: int = Field(99, ge=-1, le=100, description="JPEG XL level (UMI's)")
    jpegxl_effort: int | None = Field(
        2,
        ge=1,
        le=9,
        description="JPEG XL effort (2: on real GoPro frames the mean error of 3, files 3 "
        "percent larger, encoded 20-30 percent faster; None: imagecodecs' default, 5 in 2026.3)",
    )
    mask_gripper: bool = Field(True, description="black out the gripper as UMI does")
    mask_mirror: bool = Field(False, description="black out the side mirrors (UMI --no_mirror)")
    inpaint_tags: bool = Field(
        True, description="paint over the ArUco tags in the GoPro frames, as UMI does"
    )
    workers: int = Field(0, ge=0, le=256, description="decode processes (0: one per CPU)")
    min_episode_frames: int = Field(
        24, ge=1, le=100_000, description="tracked runs shorter than this are dropped"
    )
    # camera-to-TCP offset (metres, camera frame), UMI's: 0.086 down to the gripper's
    # centre line, 0.01465 camera-to-mount + 0.205 mount-to-fingertip forward
    cam_to_tcp_m: tuple[float, float, float] = Field(
        (0.0, 0.086, 0.01465 + 0.205), description="camera-to-TCP offset (m, camera frame)"
    )
    future_offset_s: float = Field(
        0.1, ge=0, le=60, description="pretrain: the future frame's offset"
    )
    task: str = Field("", max_length=500, description="task text (LeRobot); default: the session's")
    # LeRobot's own defaults (lerobot.datasets.utils): files roll over past these sizes
    data_files_size_in_mb: float = Field(100, gt=0, description="LeRobot: parquet file size")
    video_files_size_in_mb: float = Field(200, gt=0, description="LeRobot: video file size")
    chunks_size: int = Field(1000, ge=1, description="LeRobot: files per chunk folder")
    bimanual: bool = Field(
        False, description="umi: two grippers recorded at once -> robot0/robot1, camera0/camera1"
    )
    robot0: str | None = Field(
        None,
        max_length=96,
        description="bimanual: the device (or session) id that is robot0 (default: UMI's "
        "right-to-left rule, the right gripper is robot0)",
    )


class ExportStats(BaseModel):
    episodes: int
    frames: int
    keys: list[str]


@dataclass(frozen=True)
class ExportFormat:
    name: str
    description: str
    needs: tuple[Need, ...]
    default_episodes: EpisodeChoice
    is_file: bool  # the dataset is one file (a zip) rather than a folder
    suffix: str  # what the name given to --out should end with (a hint only)
    # (plan, destination, scratch folder, options, progress) -> what was written
    write: Callable[[ExportPlan, Path, Path, ExportOptions, Progress], ExportStats]
    train_hint: str = ""
