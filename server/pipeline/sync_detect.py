"""Sync-marker ids seen in each frame: the sync camera's JPEGs and the GoPro video.

A frame gets the id of the one `DICT_4X4_1000` marker (100-999) it shows, or -1 when it
shows none or more than one (a frame taken mid-change can show a blend that reads as
either id, neither, or both: the aligner measures those blends from thumbnails rather than
trusting the id, see `sync_exposure`). GoPro
frames are detected on a downscaled luma plane (ids need no sub-pixel corners) in worker
threads while the decoder runs, so detection keeps up with decode; a keyframe scan first
finds the sync phases so that only they are decoded densely, and of those frames a small
thumbnail is kept, from which `sync_exposure` measures blends.
"""

from __future__ import annotations

import threading
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import simplejpeg

from server.pipeline.video import Chapter, iter_gray_frames
from shared.mcapio import read_session_images
from shared.sync_markers import SYNC_ID_MAX, SYNC_ID_MIN

NO_ID = -1
DETECT_WIDTH = 480  # px: the GoPro frame is downscaled to this width for detection
SYNC_CAMERA_WIDTH = 640  # the sync camera (640x480) is detected at full size
THUMB_WIDTH = 160  # px: kept per densely decoded frame to measure blends and the field


@dataclass(frozen=True)
class FrameIds:
    """Per frame: its time and the marker id it shows (NO_ID when none)."""

    times: np.ndarray  # int64 ns (sync camera, session clock) or float64 s (GoPro video time)
    ids: np.ndarray  # int32
    # small images for blend fractions, by frame index: an (n, h, w) uint8 array, or a dict
    # holding only the frames detected densely (the sync camera's)
    thumbs: np.ndarray | dict[int, np.ndarray] | None = None
    # the marker's four corners in thumbnail pixels (ArUco order), of the frames that showed one
    corners: dict[int, np.ndarray] | None = None

    @property
    def detected(self) -> int:
        return int(np.count_nonzero(self.ids != NO_ID))


def make_detector() -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    # two threshold windows instead of OpenCV's three: the marker is large and sharp-edged
    params.adaptiveThreshWinSizeMin = 7
    params.adaptiveThreshWinSizeMax = 17
    params.adaptiveThreshWinSizeStep = 10
    params.minMarkerPerimeterRate = 0.1  # the sync marker fills much of the view
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000)
    return cv2.aruco.ArucoDetector(dictionary, params)


def frame_id(detector: cv2.aruco.ArucoDetector, gray: np.ndarray) -> int:
    """The single sync-marker id in `gray`, or NO_ID (none, or several different ones)."""
    return detect_marker(detector, gray)[0]


def detect_marker(
    detector: cv2.aruco.ArucoDetector, gray: np.ndarray
) -> tuple[int, np.ndarray | None]:
    """(id, its 4x2 corners in `gray`'s pixels) of the single sync marker, or (NO_ID, None)."""
    corners, ids, _ = detector.detectMarkers(gray)
    if ids is None:
        return NO_ID, None
    found = [(int(i), c) for i, c in zip(ids.ravel(), corners, strict=True)
             if SYNC_ID_MIN <= int(i) <= SYNC_ID_MAX]  # fmt: skip
    if len({i for i, _ in found}) != 1:
        return NO_ID, None
    return found[0][0], np.asarray(found[0][1], np.float32).reshape(4, 2)


def downscale(gray: np.ndarray, width: int = DETECT_WIDTH) -> np.ndarray:
    h, w = gray.shape
    if w <= width:
        return gray
    # bilinear, not INTER_AREA: area averaging at a non-integer factor costs ~10x more at 2.7K
    # and the marker's modules stay many pixels wide either way
    return cv2.resize(gray, (width, round(h * width / w)), interpolation=cv2.INTER_LINEAR)


class _SparseScan:
    """Detect every `every`-th frame until one shows a marker; then the up to 2 x `every`
    frames before it (a missed probe may have been a blend at the phase's start) and every
    frame after, until `every` frames in a row show none."""

    def __init__(self, every: int) -> None:
        self.every = every
        self.detector = make_detector()
        self.buffer: deque[int] = deque(maxlen=2 * every)  # indices of undetected frames
        self.misses = every  # start sparse
        self.ids: list[int] = []
        self.jpegs: dict[int, bytes] = {}
        self.thumbs: dict[int, np.ndarray] = {}
        self.corners: dict[int, np.ndarray] = {}

    def _id(self, jpeg: bytes, index: int) -> int:
        gray = downscale(
            simplejpeg.decode_jpeg(jpeg, colorspace="GRAY")[:, :, 0], SYNC_CAMERA_WIDTH
        )
        self.thumbs[index] = thumbnail(gray)
        marker, corners = detect_marker(self.detector, gray)
        if corners is not None:
            self.corners[index] = corners * (THUMB_WIDTH / gray.shape[1])
        return marker

    def add(self, jpeg: bytes) -> None:
        i = len(self.ids)
        dense = self.misses < self.every
        if not dense and i % self.every:
            self.ids.append(NO_ID)
            self.buffer.append(i)
            self.jpegs[i] = jpeg
            self._forget()
            return
        marker = self._id(jpeg, i)
        self.ids.append(marker)
        self.misses = 0 if marker != NO_ID else self.misses + 1
        if marker != NO_ID and not dense:
            for k in self.buffer:  # the frames just before the phase's first probe hit
                self.ids[k] = self._id(self.jpegs[k], k)
        if marker != NO_ID:
            self.buffer.clear()
            self.jpegs.clear()

    def _forget(self) -> None:
        for k in [k for k in self.jpegs if k not in self.buffer]:
            del self.jpegs[k]


def detect_sync_camera(raw_dir: Path, topic: str, scan_every: int = 8) -> FrameIds:
    """Ids of the sync camera's frames in capture-time order (every frame's time; frames
    away from the sync phases are probed only every `scan_every`-th and get NO_ID)."""
    scan = _SparseScan(max(1, scan_every))
    times = []
    for frame in read_session_images(raw_dir, topic):
        times.append(frame.log_time_ns)
        scan.add(frame.jpeg)
    order = np.argsort(np.asarray(times, np.int64), kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    thumbs = {int(rank[i]): t for i, t in scan.thumbs.items()}
    corners = {int(rank[i]): c for i, c in scan.corners.items()}
    return FrameIds(
        np.asarray(times, np.int64)[order], np.asarray(scan.ids, np.int32)[order], thumbs, corners
    )


def thumbnail(gray: np.ndarray) -> np.ndarray:
    h, w = gray.shape
    return cv2.resize(gray, (THUMB_WIDTH, round(h * THUMB_WIDTH / w)), interpolation=cv2.INTER_AREA)


def _detect_frames(frames, width: int, workers: int, thumbs: bool = False) -> FrameIds:
    """Ids of the given GrayFrames; detection overlaps decoding in `workers` threads.
    With `thumbs`, a `thumbnail` of every frame is kept too."""
    local = threading.local()

    def work(gray: np.ndarray) -> tuple[int, np.ndarray | None, np.ndarray | None]:
        if not hasattr(local, "detector"):
            local.detector = make_detector()
        small = downscale(gray, width)
        marker, corners = detect_marker(local.detector, small)
        if corners is not None:
            corners = corners * (THUMB_WIDTH / small.shape[1])
        return marker, thumbnail(small) if thumbs else None, corners

    times: list[float] = []
    out: list[tuple[int, np.ndarray | None, np.ndarray | None]] = []
    pending: deque = deque()
    with ThreadPoolExecutor(workers) as pool:
        for frame in frames:
            while len(pending) >= 2 * workers:
                out.append(pending.popleft().result())
            pending.append(pool.submit(work, frame.gray))
            times.append(frame.time_s)
        out.extend(f.result() for f in pending)
    ids = np.asarray([i for i, _, _ in out], np.int32)
    kept = np.stack([t for _, t, _ in out]) if thumbs and out else None
    corners = {k: c for k, (_, _, c) in enumerate(out) if c is not None} if thumbs else None
    return FrameIds(np.asarray(times, np.float64), ids, kept, corners)


def marker_spans(keys: FrameIds) -> list[tuple[float, float]]:
    """Video-time spans to decode densely: around every keyframe that shows a marker,
    from the keyframe before it to the keyframe after it, merged."""
    t = keys.times
    spans: list[tuple[float, float]] = []
    for k in np.flatnonzero(keys.ids != NO_ID):
        a = t[k - 1] if k > 0 else t[k]
        b = t[k + 1] if k + 1 < len(t) else np.inf
        if spans and a <= spans[-1][1]:
            spans[-1] = (spans[-1][0], max(spans[-1][1], b))
        else:
            spans.append((float(a), float(b)))
    return spans


def detect_gopro(
    chapters: list[Chapter], width: int = DETECT_WIDTH, workers: int = 2, scan: bool = True
) -> FrameIds:
    """Ids in the GoPro frames. With `scan`, the keyframes are decoded first and only the
    stretches around keyframes that show a marker are decoded densely (the sync phases);
    frames left out carry no marker information, like missed detections."""
    if not scan:
        return _detect_frames(iter_gray_frames(chapters), width, workers)
    keys = _detect_frames(iter_gray_frames(chapters, keyframes_only=True), width, workers)
    spans = marker_spans(keys)
    if not spans:
        return keys
    return _detect_frames(iter_gray_frames(chapters, spans=spans), width, workers, thumbs=True)
