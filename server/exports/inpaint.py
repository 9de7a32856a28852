"""UMI's tag inpainting: the ArUco tags seen in a GoPro frame are painted over before the
gripper mask and the resize, so that a policy never sees them (docs/exports.md, "Images").

What UMI's `07_generate_replay_buffer.py` does with `umi.common.cv_util.inpaint_tag`, per
tag detected in the frame (its `tag_detection.pkl`; here `derived/gripper_tags.npz`, kept
by the gripper stage): the tag's four corners are grown about their mean by 1.4, 16 points
are sampled evenly along the grown quadrilateral's outline (corner 0 twice, coordinates
truncated to pixels and clipped to the image), and the quadrilateral is filled with the
per-channel median colour of those samples. A frame where a tag was not detected is left
as it is, as in UMI.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from server.pipeline.derived import GRIPPER_TAGS_NPZ

if TYPE_CHECKING:
    from server.exports.plan import ExportPlan
    from server.exports.spec import ExportOptions

TAG_SCALE = 1.4  # UMI's inpaint_tag(tag_scale=1.4)
OUTLINE_SAMPLES = 16  # UMI's inpaint_tag(n_samples=16)

# per block: (the frame's row in the block, per tag), (tags, 4, 2) corners in pixels
BlockTags = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class SessionTags:
    """The markers detected in a session's GoPro frames, sorted by frame."""

    frame: np.ndarray  # (n,) GoPro frame index across chapters
    tag_id: np.ndarray  # (n,)
    corners: np.ndarray  # (n, 4, 2) float32, full-resolution pixels


def read_tags(derived: Path) -> SessionTags | None:
    """`derived/gripper_tags.npz`, or None when the gripper stage did not write it (it has
    not run, or ran before its version 2)."""
    path = Path(derived) / GRIPPER_TAGS_NPZ
    if not path.exists():
        return None
    with np.load(path) as z:
        frame, tag_id, corners = z["frame"], z["tag_id"], z["corners"]
    order = np.argsort(frame, kind="stable")
    return SessionTags(frame[order], tag_id[order], corners[order].reshape(-1, 4, 2))


def block_tags(tags: SessionTags | None, frames: np.ndarray) -> BlockTags | None:
    """The tags of a block of consecutive GoPro frames, by row in the block."""
    if tags is None or not len(frames):
        return None
    lo = int(np.searchsorted(tags.frame, frames[0], "left"))
    hi = int(np.searchsorted(tags.frame, frames[-1], "right"))
    return (tags.frame[lo:hi] - frames[0]).astype(np.int32), tags.corners[lo:hi]


def inpaint_tag(img: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Fill one tag's grown quadrilateral with the median colour of its outline, in place."""
    corners = np.asarray(corners, np.float64).reshape(4, 2)
    centre = corners.mean(0)
    grown = centre + TAG_SCALE * (corners - centre)
    ring = np.vstack([grown, grown[:1]])
    s = np.linspace(0.0, 4.0, OUTLINE_SAMPLES)  # along the outline, one unit per side
    side = np.minimum(s.astype(np.int64), 3)
    points = ring[side] + (s - side)[:, None] * (ring[side + 1] - ring[side])
    points = points.astype(np.int32)  # truncated, as UMI's
    h, w = img.shape[:2]
    colours = img[np.clip(points[:, 1], 0, h - 1), np.clip(points[:, 0], 0, w - 1)]
    colour = np.median(colours, axis=0).astype(img.dtype)
    cv2.fillPoly(img, [grown.astype(np.int32)], color=np.atleast_1d(colour).tolist())
    return img


def inpaint_frame(img: np.ndarray, tags: BlockTags | None, row: int, enabled: bool) -> np.ndarray:
    """Inpaint the tags of the block's frame `row` (the image pipeline's hook)."""
    if enabled and tags is not None:
        for corners in tags[1][tags[0] == row]:
            inpaint_tag(img, corners)
    return img


NOT_KEPT = (
    f"no derived/{GRIPPER_TAGS_NPZ} (the gripper stage has not run, or ran before its "
    "version 2): tags were not inpainted"
)


def provenance(plan: ExportPlan, options: ExportOptions) -> dict:
    """What the export did about tags, per session: for `<out>.provenance.json`."""
    sessions = {}
    for s in plan.sessions:
        if not options.inpaint_tags:
            sessions[s.session_id] = {"inpainted": False, "reason": "turned off (inpaint_tags)"}
        elif s.tags is None:
            sessions[s.session_id] = {"inpainted": False, "reason": NOT_KEPT}
        else:
            ids = sorted({int(i) for i in s.tags.tag_id})
            sessions[s.session_id] = {
                "inpainted": True,
                "detections": len(s.tags.frame),
                "frames": len(np.unique(s.tags.frame)),
                "tag_ids": ids,
            }
    return {
        "enabled": options.inpaint_tags,
        "method": f"UMI's inpaint_tag: corners grown x{TAG_SCALE}, filled with the median "
        f"colour of {OUTLINE_SAMPLES} samples on the outline",
        "sessions": sessions,
    }


def not_inpainted(record: dict | None) -> list[str]:
    """One line per session whose tags were not inpainted though inpainting was on."""
    if not record or not record.get("enabled"):
        return []
    return [f"{sid}: {v['reason']}" for sid, v in record["sessions"].items() if not v["inpainted"]]
