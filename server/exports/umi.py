"""`--format umi`: UMI's `dataset.zarr.zip`, with the tactile images beside the GoPro's.

Keys (N steps, one per GoPro frame): `robot0_eef_pos` (N,3), `robot0_eef_rot_axis_angle`
(N,3), `robot0_gripper_width` (N,1) float32; `robot0_demo_start_pose`,
`robot0_demo_end_pose` (N,6) float64; `camera0_rgb`, `camera0_left_tactile`,
`camera0_right_tactile` (N,H,W,3) uint8, JPEG XL, one frame per chunk; `meta/episode_ends`.
A bimanual plan (server/exports/bimanual.py) adds the same keys for `robot1`/`camera1`,
step for step (docs/exports.md, "Bimanual").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from server.exports.images import episode_ends, write_images
from server.exports.keys import robot_keys
from server.exports.plan import ExportPlan
from server.exports.spec import ExportFormat, ExportOptions, ExportStats, Progress


def robots(plan: ExportPlan) -> int:
    """1, or 2 for a bimanual plan (every episode has its robot1 partner)."""
    return 2 if plan.episodes and all(e.partner is not None for e in plan.episodes) else 1


def lowdim_arrays(plan: ExportPlan) -> dict[str, np.ndarray]:
    out = {}
    for robot in range(robots(plan)):
        episodes = plan.arm(robot).episodes
        pose = np.concatenate([e.tcp_pose for e in episodes])
        width = np.concatenate([e.width for e in episodes])
        start = np.concatenate([np.tile(e.demo_start_pose, (len(e), 1)) for e in episodes])
        end = np.concatenate([np.tile(e.demo_end_pose, (len(e), 1)) for e in episodes])
        k = robot_keys(robot)
        out[k["eef_pos"]] = pose[:, :3].astype(np.float32)
        out[k["eef_rot"]] = pose[:, 3:].astype(np.float32)
        out[k["gripper_width"]] = width[:, None].astype(np.float32)
        out[k["demo_start_pose"]] = start.astype(np.float64)
        out[k["demo_end_pose"]] = end.astype(np.float64)
    return out


def write_umi(
    plan: ExportPlan, dest: Path, scratch: Path, options: ExportOptions, progress: Progress
) -> ExportStats:
    from server.exports.replay_buffer import ReplayBufferWriter, verify  # the export extra

    writer = ReplayBufferWriter(dest, episode_ends(plan))
    n = robots(plan)
    try:
        lowdim = lowdim_arrays(plan)
        for name, values in lowdim.items():
            writer.lowdim(name, values)
        images = []
        for camera in range(n):

            def part(f: float, m: str, camera: int = camera) -> None:
                progress((camera + f) / n, m if n == 1 else f"camera{camera}: {m}")

            images += write_images(plan.arm(camera), writer, scratch, options, part, camera)
    finally:
        writer.close()
    verify(dest)
    return ExportStats(episodes=len(plan.episodes), frames=plan.frames, keys=[*lowdim, *images])


FORMAT = ExportFormat(
    name="umi",
    description="UMI's replay buffer (dataset.zarr.zip) with camera0 tactile images "
    "(--bimanual: robot1/camera1 too)",
    needs=("slam", "filter", "gripper"),
    default_episodes="valid",
    is_file=True,
    suffix=".zarr.zip",
    write=write_umi,
    train_hint="UMI: python train.py --config-name=train_diffusion_unet_timm_umi_workspace "
    "task.dataset_path=<path> (add the tactile keys to shape_meta, docs/exports.md; "
    "bimanual: task=umi_bimanual)",
)
