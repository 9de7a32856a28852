"""`--format pretrain`: the action-free set for tactile pre-training.

Every episode (SLAM success or not): per step the GoPro frame and both tactile frames, and
`future_index`, the step `future_offset_s` later in the same episode (its last step at the
end), in the UMI export's zarr layout (`data/`, `meta/episode_ends`), without poses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from server.exports.images import episode_ends, write_images
from server.exports.keys import FUTURE_INDEX
from server.exports.plan import ExportPlan
from server.exports.spec import ExportFormat, ExportOptions, ExportStats, Progress


def future_index(ends: np.ndarray, offset_steps: int) -> np.ndarray:
    starts = np.concatenate([[0], ends[:-1]])
    return np.concatenate(
        [
            np.minimum(np.arange(a, b) + offset_steps, b - 1)
            for a, b in zip(starts, ends, strict=True)
        ]
    ).astype(np.int64)


def write_pretrain(
    plan: ExportPlan, dest: Path, scratch: Path, options: ExportOptions, progress: Progress
) -> ExportStats:
    from server.exports.replay_buffer import ReplayBufferWriter, verify  # the export extra

    ends = episode_ends(plan)
    offset = max(1, round(options.future_offset_s * plan.fps))
    writer = ReplayBufferWriter(dest, ends)
    try:
        writer.lowdim(FUTURE_INDEX, future_index(ends, offset))
        images = write_images(plan, writer, scratch, options, progress)
    finally:
        writer.close()
    verify(dest)
    return ExportStats(
        episodes=len(plan.episodes), frames=plan.frames, keys=[FUTURE_INDEX, *images]
    )


FORMAT = ExportFormat(
    name="pretrain",
    description="action-free images for tactile pre-training (zarr.zip, every episode)",
    needs=(),
    default_episodes="all",
    is_file=True,
    suffix=".zarr.zip",
    write=write_pretrain,
    train_hint="ViTaMIn tactile pre-training: vitamin-server train pretrain --dataset <path>",
)
