"""Shared by the zarr formats: stream an export's images into a replay buffer."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from server.exports.frames import ImageSettings, Sink, plan_blocks, render_blocks, spool_tactile
from server.exports.keys import image_keys
from server.exports.plan import TACTILE, ExportPlan
from server.exports.spec import ExportOptions, Progress

if TYPE_CHECKING:
    from server.exports.replay_buffer import ReplayBufferWriter


def settings_of(options: ExportOptions) -> ImageSettings:
    return ImageSettings(
        size=options.image_size,
        tactile_size=options.tactile_size,
        mask_gripper=options.mask_gripper,
        mask_mirror=options.mask_mirror,
        inpaint_tags=options.inpaint_tags,
    )


def episode_ends(plan: ExportPlan) -> np.ndarray:
    return np.cumsum([len(e) for e in plan.episodes]).astype(np.int64)


def tactile_names(plan: ExportPlan) -> list[str]:
    """The fingers every exported episode has (a key must cover every step)."""
    return [n for n in TACTILE if all(n in e.tactile_index for e in plan.episodes)]


def write_images(
    plan: ExportPlan,
    writer: ReplayBufferWriter,
    scratch: Path,
    options: ExportOptions,
    progress: Progress,
    camera: int = 0,
) -> list[str]:
    """Create the image arrays of `camera` and fill every chunk; returns the keys written."""
    keys = image_keys(camera)
    names = tactile_names(plan)
    level, effort = options.compression_level, options.jpegxl_effort
    writer.image_array(keys["gopro"], options.image_size, level, effort)
    for n in names:
        writer.image_array(keys[n], options.tactile_size, level, effort)
    progress(0.0, "copying tactile frames")
    spool = spool_tactile(plan, scratch)
    blocks = [b for bs in plan_blocks(plan, spool, scratch, names) for b in bs]
    sink = Sink("jpegxl", level=level, effort=effort)
    step, total = 0, plan.frames
    for out in render_blocks(blocks, settings_of(options), sink, options.workers):
        for i, chunk in enumerate(out.gopro):
            writer.put_chunk(keys["gopro"], step + i, chunk)
        for n, chunks in out.tactile.items():
            for i, chunk in enumerate(chunks):
                writer.put_chunk(keys[n], step + i, chunk)
        step += out.count
        progress(step / total, f"{step} of {total} frames")
    return [keys["gopro"], *(keys[n] for n in names)]
