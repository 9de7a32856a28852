"""The table tag: world frame and monocular scale (UMI's SLAM-tag calibration).

The tag (id 13, 0.16 m in UMI's aruco_config) lies on the table. Each sighting gives the
camera's pose in the tag's frame in metres; the SLAM trajectory gives the same cameras in
SLAM's frame. A similarity (monocular: scale unknown) or rigid (inertial: metric already)
fit of the SLAM camera positions onto the tag-frame ones (Umeyama, outliers dropped)
moves the trajectory into the tag frame (x, y on the tag, z out of the table).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from server.pipeline.gripper import Fisheye

MIN_SIGHTINGS = 5
MIN_SPREAD_M = 0.03  # the cameras that saw the tag must span this much for a scale


@dataclass(frozen=True)
class TagFit:
    R: np.ndarray
    t: np.ndarray
    scale: float
    used: int
    rms_m: float


class TagDetector:
    """Finds one tag's corners: a plain ArUco pass over the frame, then AprilTag edge
    refinement on a crop around the tag only. AprilTag refinement gives the least biased
    corners on rendered fisheye frames (tag distance +2.0 %, against +2.8 % subpixel,
    +3.2 % none; bench/bench_slam.py's scene) but costs 3x a plain pass over a whole
    960x720 frame; on the crop its corners match the whole-frame ones within 0.15 px."""

    PAD = 0.5  # crop margin, in tag sizes

    def __init__(self, dictionary: int) -> None:
        words = cv2.aruco.getPredefinedDictionary(dictionary)
        self.coarse = cv2.aruco.ArucoDetector(words, cv2.aruco.DetectorParameters())
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
        self.fine = cv2.aruco.ArucoDetector(words, params)

    @staticmethod
    def _find(det: cv2.aruco.ArucoDetector, img: np.ndarray, tag_id: int) -> np.ndarray | None:
        corners, ids, _ = det.detectMarkers(img)
        if ids is None or tag_id not in ids.ravel():
            return None
        return corners[list(ids.ravel()).index(tag_id)].reshape(4, 2).astype(np.float64)

    def corners(self, gray: np.ndarray, tag_id: int) -> np.ndarray | None:
        """(4, 2) pixel corners of `tag_id` in ArUco's order, or None."""
        rough = self._find(self.coarse, gray, tag_id)
        if rough is None:
            return None
        lo, hi = rough.min(0), rough.max(0)
        pad = self.PAD * (hi - lo).max() + 8
        x0, y0 = np.maximum(0, lo - pad).astype(int)
        x1, y1 = np.minimum([gray.shape[1], gray.shape[0]], hi + pad).astype(int)
        fine = self._find(self.fine, np.ascontiguousarray(gray[y0:y1, x0:x1]), tag_id)
        return None if fine is None else fine + [x0, y0]


def tag_pose(
    gray: np.ndarray, det: TagDetector, tag_id: int, size_m: float, cam: Fisheye
) -> np.ndarray | None:
    """T_cam_tag (4x4) of the tag in a frame, or None when it is not seen."""
    c = det.corners(gray, tag_id)
    if c is None:
        return None
    norm = cv2.fisheye.undistortPoints(c.reshape(1, 4, 2), cam.K, cam.D).reshape(4, 2)
    s = size_m / 2
    obj = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]], np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, norm, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    return T


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool):
    """s, R, t minimising |dst - (s R src + t)|^2."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, D, Vt = np.linalg.svd(b.T @ a / len(src))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / (a**2).sum(1).mean()) if with_scale else 1.0
    return s, R, mu_d - s * R @ mu_s


def fit_tag_frame(slam_pos: np.ndarray, tag_pos: np.ndarray, with_scale: bool) -> TagFit | None:
    """The map from SLAM positions to tag-frame positions, or None when too few/too close."""
    if len(slam_pos) < MIN_SIGHTINGS:
        return None
    if with_scale and np.linalg.norm(tag_pos.std(0)) < MIN_SPREAD_M:
        return None
    keep = np.ones(len(slam_pos), bool)
    for _ in range(3):  # refit without the sightings far off the fit (IPPE flips, blur)
        s, R, t = umeyama(slam_pos[keep], tag_pos[keep], with_scale)
        err = np.linalg.norm(tag_pos - (s * slam_pos @ R.T + t), axis=1)
        new = err <= max(3 * np.median(err[keep]), 0.01)
        if new.sum() < MIN_SIGHTINGS or np.array_equal(new, keep):
            break
        keep = new
    s, R, t = umeyama(slam_pos[keep], tag_pos[keep], with_scale)
    err = np.linalg.norm(tag_pos[keep] - (s * slam_pos[keep] @ R.T + t), axis=1)
    return TagFit(R, t, s, int(keep.sum()), float(np.sqrt((err**2).mean())))
