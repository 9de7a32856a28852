"""The regions of a GoPro frame that SLAM must not use: UMI's gripper, finger and mirror
polygons, and the lens rim past the field where Kannala-Brandt unprojection is valid.

pyorbslam3 takes no mask image, so the regions are painted flat (one grey level, no
texture, no corners) before a frame is tracked. UMI defines the polygons in pixels of a
2704x2028 frame; they are kept as coordinates relative to the frame centre in units of
the frame height, so they scale to any 4:3 size.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from server.pipeline.gripper import Fisheye

UMI_SIZE = (2704, 2028)
# Left halves in UMI's 2704x2028 pixels; the right halves are their mirror images.
MIRROR_LEFT = ((540, 1700), (680, 1450), (590, 1070), (290, 1130), (290, 1770), (550, 1770))
GRIPPER_LEFT = ((1352, 1730), (1100, 1700), (650, 1500), (0, 1350), (0, 2028), (1352, 2704))
# The finger trapezoid: height, top and bottom width as fractions of the frame height.
FINGER = (0.37, 0.25, 1.4)
FLAT_LEVEL = 0  # what masked pixels are painted with


def _canonical(pts) -> np.ndarray:
    w, h = UMI_SIZE
    return (np.asarray(pts, np.float64) - [w / 2, h / 2]) / h


def _mirrored(left: np.ndarray) -> list[np.ndarray]:
    right = left.copy()
    right[:, 0] *= -1
    return [left, right]


def _finger() -> np.ndarray:
    height, top, bottom = FINGER
    y0, y1 = 0.5 - height, 0.5
    return np.array([[-bottom / 2, y1], [-top / 2, y0], [top / 2, y0], [bottom / 2, y1]])


def polygons(mirror: bool = True, gripper: bool = True, finger: bool = True) -> list[np.ndarray]:
    """The masked polygons in canonical coordinates (centre origin, frame-height units)."""
    out: list[np.ndarray] = []
    if mirror:
        out += _mirrored(_canonical(MIRROR_LEFT))
    if gripper:
        out += _mirrored(_canonical(GRIPPER_LEFT))
    if finger:
        out.append(_finger())
    return out


def field_mask(cam: Fisheye, max_field_deg: float) -> np.ndarray:
    """True where a pixel sees more than `max_field_deg` off the optical axis."""
    w, h = cam.size
    k = cam.D.ravel()
    theta = np.radians(max_field_deg)
    t2 = theta * theta
    r = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
    xs, ys = np.meshgrid(np.arange(w), np.arange(h))
    mx = (xs - cam.K[0, 2]) / cam.K[0, 0]
    my = (ys - cam.K[1, 2]) / cam.K[1, 1]
    return np.hypot(mx, my) > r


@lru_cache(maxsize=4)
def _cached(key: tuple) -> np.ndarray:
    size, flags, K, D, max_field_deg = key
    w, h = size
    mask = np.zeros((h, w), np.uint8)
    for poly in polygons(*flags):
        pts = np.round(poly * h + [w / 2, h / 2]).astype(np.int32)
        cv2.fillPoly(mask, [pts], 255)
    if max_field_deg is not None:
        cam = Fisheye(np.asarray(K).reshape(3, 3), np.asarray(D).reshape(4, 1), size)
        mask[field_mask(cam, max_field_deg)] = 255
    return mask > 0


def mask_for(
    cam: Fisheye,
    *,
    mirror: bool = True,
    gripper: bool = True,
    finger: bool = True,
    max_field_deg: float | None = 85.0,
) -> np.ndarray:
    """Boolean (h, w) mask of the pixels to paint flat."""
    key = (
        tuple(cam.size),
        (mirror, gripper, finger),
        tuple(cam.K.ravel()),
        tuple(cam.D.ravel()),
        max_field_deg,
    )
    return _cached(key)


def paint(gray: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The frame with the masked pixels flat (a copy)."""
    out = gray.copy()
    out[mask] = FLAT_LEVEL
    return out
