"""`--format umi`: UMI's `dataset.zarr.zip`, with the tactile images beside the GoPro's.

Keys (N steps, one per GoPro frame): `robot0_eef_pos` (N,3), `robot0_eef_rot_axis_angle`
(N,3), `robot0_gripper_width` (N,1) float32; `robot0_demo_start_pose`,
`robot0_demo_end_pose` (N,6) float64; `camera0_rgb`, `camera0_left_tactile`,
`camera0_right_tactile` (N,H,W,3) uint8, JPEG XL, one frame per chunk; `meta/episode_ends`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from server.exports import keys
from server.exports.images import episode_ends, write_images
from server.exports.plan import ExportPlan
from server.exports.spec import ExportFormat, ExportOptions, ExportStats, Progress


def lowdim_arrays(plan: ExportPlan) -> dict[str, np.ndarray]:
    pose = np.concatenate([e.tcp_pose for e in plan.episodes])
    width = np.concatenate([e.width for e in plan.episodes])
    start = np.concatenate([np.tile(e.demo_start_pose, (len(e), 1)) for e in plan.episodes])
    end = np.concatenate([np.tile(e.demo_end_pose, (len(e), 1)) for e in plan.episodes])
    return {
        keys.EEF_POS: pose[:, :3].astype(np.float32),
        keys.EEF_ROT: pose[:, 3:].astype(np.float32),
        keys.GRIPPER_WIDTH: width[:, None].astype(np.float32),
        keys.DEMO_START_POSE: start.astype(np.float64),
        keys.DEMO_END_POSE: end.astype(np.float64),
    }


def write_umi(
    plan: ExportPlan, dest: Path, scratch: Path, options: ExportOptions, progress: Progress
) -> ExportStats:
    from server.exports.replay_buffer import ReplayBufferWriter, verify  # the export extra

    writer = ReplayBufferWriter(dest, episode_ends(plan))
    try:
        lowdim = lowdim_arrays(plan)
        for name, values in lowdim.items():
            writer.lowdim(name, values)
        images = write_images(plan, writer, scratch, options, progress)
    finally:
        writer.close()
    verify(dest)
    return ExportStats(episodes=len(plan.episodes), frames=plan.frames, keys=[*lowdim, *images])


FORMAT = ExportFormat(
    name="umi",
    description="UMI's replay buffer (dataset.zarr.zip) with camera0 tactile images",
    needs=("slam", "filter", "gripper"),
    default_episodes="valid",
    is_file=True,
    suffix=".zarr.zip",
    write=write_umi,
    train_hint="UMI: python train.py --config-name=train_diffusion_unet_timm_umi_workspace "
    "task.dataset_path=<path> (add the tactile keys to shape_meta, docs/exports.md)",
)
