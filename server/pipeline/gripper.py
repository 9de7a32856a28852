"""Pipeline stage `gripper`: gripper width from the finger markers in the GoPro video, as UMI
computes it.

Config (UMI's formats, accepted as they are), looked up in `raw/gripper/` of the session,
then in `<data root>/config/gripper/`:

- `aruco_config.yaml`: `aruco_dict: {predefined: DICT_4X4_50}`, `marker_size_map` (metres,
  per id, with `default`); optional `gripper_id` (fingers are ids 6g and 6g+1),
  `nominal_z` and `z_tolerance` (metres, UMI's depth filter, default 0.072 +- 0.008);
- `gopro_intrinsics.json`: OpenICC fisheye intrinsics, scaled to the video's resolution;
- optional calibration: `gripper_range.json` (UMI's: `min_width`, `max_width`, the tag
  distances closed and open; plus `actual_min_width`, `actual_max_width`, the gripper's own
  widths there) and/or a clip `calibration.mp4` (the gripper closed and opened fully) that
  measures `min_width`/`max_width` when the JSON does not give them.

Each marker's corners are refined on its edges (`refine_corners`) and its pose comes from
the undistorted corners (IPPE square); the width is the x distance of the two finger
markers, or twice the x offset of the one seen. Without the actual widths the width is
the raw tag-to-tag distance (`calibrated: false` in the summary); with them it is mapped
linearly onto the gripper's own. Widths are interpolated over frames without a detection,
and the detection rate is reported. Output: `derived/gripper_width.npz` (`t_s`, `width_m` raw
with NaN where not detected, `width_interp_m`, `detected`) and `derived/gripper_width.json`.

`derived/gripper_tags.npz` keeps, per detection of every marker with a configured size (as
UMI's `tag_detection.pkl` does: the finger tags, and any other tag in view), `frame` (GoPro
frame index across chapters, as the episode frame tables count them), `t_s`, `tag_id` and
`corners` (4 x 2, float32, full-resolution pixels, ArUco's order): the exports inpaint the
tags with them (`server/exports/inpaint.py`, docs/exports.md).
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml
from pydantic import BaseModel

from server.pipeline.derived import GRIPPER_TAGS_NPZ as TAGS_NPZ
from server.pipeline.derived import GRIPPER_WIDTH_JSON as WIDTH_JSON
from server.pipeline.derived import GRIPPER_WIDTH_NPZ as WIDTH_NPZ
from server.pipeline.episodes import nearest, read_episodes
from server.pipeline.stage import Stage, StageContext, StageSkipped
from server.pipeline.video import Chapter, frame_times, iter_gray_frames, probe_chapters
from shared.manifest import write_atomic

ARUCO_CONFIG = "aruco_config.yaml"
INTRINSICS = "gopro_intrinsics.json"
RANGE = "gripper_range.json"
CALIBRATION_CLIP = "calibration.mp4"
DETECT_WIDTH = 960  # detect on frames at most this wide, refine at full (docs/benchmarks.md)


class GripperError(ValueError):
    """The gripper config or calibration is missing or malformed."""


class GripperRange(BaseModel):
    """UMI's gripper_range.json: the tag-to-tag distance measured with the gripper fully
    closed and fully open, and (our addition) the gripper's own widths there."""

    min_width: float
    max_width: float
    actual_min_width: float | None = None  # what min_width really is (default: as measured)
    actual_max_width: float | None = None


class GripperSummary(BaseModel):
    frames: int
    detected_frames: int
    detection_rate: float
    both_fingers_rate: float
    left_id: int
    right_id: int
    min_width_m: float | None
    max_width_m: float | None
    calibration: GripperRange | None
    calibration_source: str
    calibrated: bool = False  # False: widths are the raw tag-to-tag distance
    width_meaning: str = ""


@dataclass(frozen=True)
class Fisheye:
    K: np.ndarray
    D: np.ndarray
    size: tuple[int, int]


@dataclass(frozen=True)
class GripperConfig:
    directory: Path
    dictionary: int
    sizes: dict[int, float]
    default_size: float | None
    gripper_id: int
    nominal_z: float
    z_tolerance: float
    intrinsics: dict

    @property
    def left_id(self) -> int:
        return 6 * self.gripper_id

    @property
    def right_id(self) -> int:
        return 6 * self.gripper_id + 1

    def size_of(self, marker_id: int) -> float | None:
        return self.sizes.get(marker_id, self.default_size)

    def files(self) -> list[Path]:
        names = (ARUCO_CONFIG, INTRINSICS, RANGE, CALIBRATION_CLIP)
        return [self.directory / n for n in names if (self.directory / n).exists()]


def find_config(session_dir: Path) -> GripperConfig | None:
    """The gripper config of a session (its own, else the data root's), or None."""
    session_dir = Path(session_dir)
    for d in (session_dir / "raw" / "gripper", session_dir.parent.parent / "config" / "gripper"):
        if (d / ARUCO_CONFIG).exists() and (d / INTRINSICS).exists():
            return load_config(d)
    return None


def load_config(directory: Path) -> GripperConfig:
    try:
        cfg = yaml.safe_load((directory / ARUCO_CONFIG).read_text())
        intr = json.loads((directory / INTRINSICS).read_text())
        name = cfg["aruco_dict"]["predefined"]
        sizes = {k: float(v) for k, v in cfg["marker_size_map"].items() if isinstance(k, int)}
        default = cfg["marker_size_map"].get("default")
        return GripperConfig(
            directory=directory,
            dictionary=getattr(cv2.aruco, name),
            sizes=sizes,
            default_size=float(default) if default is not None else None,
            gripper_id=int(cfg.get("gripper_id", 0)),
            nominal_z=float(cfg.get("nominal_z", 0.072)),
            z_tolerance=float(cfg.get("z_tolerance", 0.008)),
            intrinsics=intr,
        )
    except (OSError, KeyError, TypeError, AttributeError, ValueError, yaml.YAMLError) as exc:
        raise GripperError(f"gripper config in {directory} is not usable: {exc}") from exc


def fisheye_for(intrinsics: dict, size: tuple[int, int]) -> Fisheye:
    """OpenICC fisheye intrinsics (UMI's JSON) scaled to a video of `size` (w, h)."""
    if intrinsics.get("intrinsic_type") != "FISHEYE":
        raise GripperError("gopro_intrinsics.json: intrinsic_type must be FISHEYE")
    i = intrinsics["intrinsics"]
    iw, ih = intrinsics["image_width"], intrinsics["image_height"]
    w, h = size
    f = i["focal_length"]
    fx, fy = f * w / iw, f * i.get("aspect_ratio", 1.0) * h / ih
    cx = (i["principal_pt_x"] - iw / 2) / iw * w + w / 2
    cy = (i["principal_pt_y"] - ih / 2) / ih * h + h / 2
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    D = np.array([i[f"radial_distortion_{k}"] for k in range(1, 5)], np.float64).reshape(4, 1)
    return Fisheye(K, D, size)


def _detector(config: GripperConfig) -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()  # corners refined here (refine_corners), not by ArUco
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(config.dictionary), params)


def marker_positions(
    gray: np.ndarray,
    detector: cv2.aruco.ArucoDetector,
    config: GripperConfig,
    cam: Fisheye,
    detect_width: int = DETECT_WIDTH,
    corners_out: dict[int, np.ndarray] | None = None,
) -> dict[int, np.ndarray]:
    """Marker id -> tvec (m, camera frame) for the finger markers in the frame, found on
    the frame downscaled to `detect_width` and refined at full resolution. `corners_out`
    receives id -> detected corners (4 x 2 full-resolution pixels) of every marker with a
    configured size."""
    h, w = gray.shape
    scale = min(1.0, detect_width / w)
    if scale < 1:
        gray_small = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        corners, ids, _ = detector.detectMarkers(gray_small)
    else:
        corners, ids, _ = detector.detectMarkers(gray)
    out: dict[int, np.ndarray] = {}
    if ids is None:
        return out
    for marker_id, c in zip(ids.ravel().tolist(), corners, strict=True):
        size = config.size_of(marker_id)
        if size is None:
            continue
        # a detection at `scale` maps back to full-resolution pixel centres like this
        pts = (c.reshape(4, 2).astype(np.float64) + 0.5) / scale - 0.5
        if corners_out is not None:
            corners_out[marker_id] = pts
        if marker_id not in (config.left_id, config.right_id):
            continue
        norm = refine_corners(gray, pts, cam)
        tvec = None if norm is None else _pose(norm, size)
        if tvec is not None:
            out[marker_id] = tvec
    return out


def refine_corners(
    gray: np.ndarray, corners_px: np.ndarray, cam: Fisheye, iterations: int = 2
) -> np.ndarray | None:
    """The outer corners of a marker's black square, undistorted (normalized image
    coordinates, 4 x 2), from straight lines fitted to its four edges; None if an edge is
    not found.

    Each edge is sampled at sub-pixel precision along its normal (where the profile crosses
    half way from the black border to the white margin: unbiased for any symmetric blur),
    the edge points are undistorted, and a line is fitted to them there, where the
    square's edges are straight; the corners are the lines' intersections. A second pass
    samples along the edges the first one found. Corner-based refinement (OpenCV's
    cornerSubPix, ArUco's own modes) measured 0.5-0.9 px off at the median on 50 px tags
    at 960x720, mostly inward; a tag that looks 1 % small reads 1 % deep, and its width
    1 % wide (docs/benchmarks.md, "Gripper width").
    """
    norm = _undistort(corners_px, cam)
    for _ in range(iterations):
        edges = _edge_points(gray, norm, cam)
        if edges is None:
            return None
        lines = [_fit_line(points) for points in edges]
        norm = np.array([_intersect(lines[k - 1], lines[k]) for k in range(4)])
    return norm


EDGE_SAMPLES = 16  # points per edge, spread over its middle 76 % (away from the corners)
EDGE_STEP_PX = 0.2  # profile sampling step along the edge normal


def _edge_points(gray: np.ndarray, norm: np.ndarray, cam: Fisheye) -> list[np.ndarray] | None:
    """Sub-pixel points of each edge (corner k to k+1 of the undistorted `norm`), returned
    undistorted; None if an edge has fewer than half its points."""
    n = EDGE_SAMPLES
    a, b = norm[:, None, :], np.roll(norm, -1, 0)[:, None, :]
    base = a + np.linspace(0.12, 0.88, n)[None, :, None] * (b - a)  # (4, n, 2)
    eps = (b - a) * 1e-3
    moved = _distort(np.concatenate([base, base + eps, base - eps]).reshape(-1, 2), cam)
    p0, ahead, behind = moved.reshape(3, 4, n, 2)  # on the edges as the lens curves them
    corners = _distort(norm, cam)
    tangent = ahead - behind
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
    normal = np.stack([tangent[..., 1], -tangent[..., 0]], -1)
    normal *= np.sign(((p0 - corners.mean(0)) * normal).sum(-1, keepdims=True))  # outward
    module = float(np.mean(np.linalg.norm(corners - np.roll(corners, -1, 0), axis=1))) / 6
    half = max(1.5, module / 2)
    offsets = np.arange(-half, half + 1e-9, EDGE_STEP_PX)
    pts = p0[..., None, :] + offsets[:, None] * normal[..., None, :]  # (4, n, offsets, 2)
    profiles = _sample(gray, pts.reshape(4 * n, len(offsets), 2))
    edge = _half_way(profiles, offsets).reshape(4, n)
    ok = np.isfinite(edge)
    if (ok.sum(1) < n // 2).any():
        return None
    found = p0 + np.nan_to_num(edge)[..., None] * normal
    undistorted = _undistort(found[ok], cam)
    return np.split(undistorted, np.cumsum(ok.sum(1))[:3])


def _sample(gray: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples of the image at `pts` (..., 2), from a float crop around them."""
    h, w = gray.shape
    x0, y0 = np.clip(np.floor(pts.reshape(-1, 2).min(0)).astype(int) - 1, 0, [w - 1, h - 1])
    x1, y1 = np.clip(np.ceil(pts.reshape(-1, 2).max(0)).astype(int) + 2, 1, [w, h])
    crop = gray[y0:y1, x0:x1].astype(np.float32)
    xs = (pts[..., 0] - x0).astype(np.float32)
    ys = (pts[..., 1] - y0).astype(np.float32)
    return cv2.remap(crop, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _half_way(profiles: np.ndarray, offsets: np.ndarray, contrast: float = 20.0) -> np.ndarray:
    """Offset where each profile (dark inside -> bright outside) first crosses half way
    between its ends; NaN where the contrast is too low or there is no crossing."""
    n = max(2, len(offsets) // 5)
    dark, bright = profiles[:, :n].mean(1), profiles[:, -n:].mean(1)
    level = (dark + bright) / 2
    first = np.argmax(profiles >= level[:, None], axis=1)
    i0 = np.clip(first - 1, 0, len(offsets) - 2)
    rows = np.arange(len(profiles))
    v0, v1 = profiles[rows, i0], profiles[rows, i0 + 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = (level - v0) / (v1 - v0)
    edge = offsets[i0] + frac * (offsets[1] - offsets[0])
    bad = (bright - dark < contrast) | (first == 0) | ~((frac >= 0) & (frac <= 1))
    return np.where(bad, np.nan, edge)


def _fit_line(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Total least squares line n . p = d through 2-D points."""
    c = points.mean(0)
    n = np.linalg.svd(points - c)[2][1]
    return n, float(n @ c)


def _intersect(l1: tuple[np.ndarray, float], l2: tuple[np.ndarray, float]) -> np.ndarray:
    return np.linalg.solve(np.array([l1[0], l2[0]]), np.array([l1[1], l2[1]]))


def _undistort(px: np.ndarray, cam: Fisheye) -> np.ndarray:
    pts = np.asarray(px, np.float64).reshape(-1, 1, 2)
    return cv2.fisheye.undistortPoints(pts, cam.K, cam.D).reshape(-1, 2)


def _distort(norm: np.ndarray, cam: Fisheye) -> np.ndarray:
    pts = np.asarray(norm, np.float64).reshape(-1, 1, 2)
    return cv2.fisheye.distortPoints(pts, cam.K, cam.D).reshape(-1, 2)


def _pose(norm: np.ndarray, size: float) -> np.ndarray | None:
    """tvec of a square marker of side `size` from its undistorted corners (IPPE square)."""
    s = size / 2
    obj = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]], np.float64)
    ok, _, tvec = cv2.solvePnP(
        obj, norm.reshape(4, 2), np.eye(3), None, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    return tvec.ravel() if ok else None


def width_of(tags: dict[int, np.ndarray], config: GripperConfig) -> tuple[float | None, int]:
    """UMI's width: right x - left x, or 2 |x| of the one finger seen (depth-filtered)."""
    zmin, zmax = config.nominal_z - config.z_tolerance, config.nominal_z + config.z_tolerance
    xs = {}
    for marker_id in (config.left_id, config.right_id):
        t = tags.get(marker_id)
        if t is not None and zmin < t[2] < zmax:
            xs[marker_id] = float(t[0])
    if len(xs) == 2:
        return xs[config.right_id] - xs[config.left_id], 2
    if len(xs) == 1:
        return 2 * abs(next(iter(xs.values()))), 1
    return None, 0


@dataclass
class TagDetections:
    """Every detected marker with a configured size, one row per detection."""

    t_s: list[float]
    tag_id: list[int]
    corners: list[np.ndarray]  # 4 x 2 full-resolution pixels

    def add(self, t_s: float, found: dict[int, np.ndarray]) -> None:
        for marker_id, pts in sorted(found.items()):
            self.t_s.append(t_s)
            self.tag_id.append(marker_id)
            self.corners.append(pts)


def measure(
    chapters: list[Chapter],
    config: GripperConfig,
    spans: list[tuple[float, float]] | None = None,
    tags: TagDetections | None = None,
) -> tuple[np.ndarray, ...]:
    """(t_s, raw width m with NaN, fingers seen per frame) over every frame (in `spans`);
    `tags` receives every sized marker's corners."""
    cam = fisheye_for(config.intrinsics, (chapters[0].width, chapters[0].height))
    detector = _detector(config)
    ts, widths, seen = [], [], []
    for frame in iter_gray_frames(chapters, spans=spans):
        found: dict[int, np.ndarray] = {}
        width, n = width_of(
            marker_positions(frame.gray, detector, config, cam, corners_out=found), config
        )
        ts.append(frame.time_s)
        widths.append(np.nan if width is None else width)
        seen.append(n)
        if tags is not None:
            tags.add(frame.time_s, found)
    return np.asarray(ts), np.asarray(widths), np.asarray(seen, np.int8)


def save_tags(
    path: Path, tags: TagDetections, frames: tuple[np.ndarray, np.ndarray], fps: float
) -> None:
    """Write `derived/gripper_tags.npz`; `frames` is (video time, frame index) of the
    session's frames, sorted by time, to number the detections."""
    t = np.asarray(tags.t_s, np.float64)
    times, index = frames
    k = nearest(times, t) if len(times) else np.zeros(len(t), np.int64)
    # a frame decoded at a span's edge that its episode's table does not hold is left out
    keep = np.abs(times[k] - t) <= 0.5 / fps if len(times) else np.zeros(len(t), bool)
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        frame=index[k][keep].astype(np.int64) if len(times) else np.zeros(0, np.int64),
        t_s=t[keep],
        tag_id=np.asarray(tags.tag_id, np.int16)[keep],
        corners=np.asarray(tags.corners, np.float32).reshape(-1, 4, 2)[keep],
    )
    write_atomic(path, buf.getvalue())


def calibration(config: GripperConfig) -> tuple[GripperRange | None, str]:
    """The calibration: gripper_range.json, its measured range (`min_width`, `max_width`)
    taken from calibration.mp4 when the file gives only the actual widths or is absent."""
    path = config.directory / RANGE
    given: dict = {}
    if path.exists():
        try:
            given = json.loads(path.read_bytes())
            if not isinstance(given, dict):
                raise ValueError("not a JSON object")
            if "min_width" in given and "max_width" in given:
                return GripperRange.model_validate(given), RANGE
        except ValueError as exc:
            raise GripperError(f"{path}: {exc}") from exc
    clip = config.directory / CALIBRATION_CLIP
    if not clip.exists():
        if given:
            raise GripperError(f"{path}: no min_width/max_width and no {CALIBRATION_CLIP}")
        return None, "none (raw widths)"
    _, widths, _ = measure(probe_chapters([clip]), config)
    if np.isfinite(widths).sum() < 2:
        raise GripperError(f"{clip}: the finger markers are not seen in the calibration clip")
    lo, hi = plateaus(widths)
    try:
        rng = GripperRange.model_validate({**given, "min_width": lo, "max_width": hi})
    except ValueError as exc:
        raise GripperError(f"{path}: {exc}") from exc
    return rng, CALIBRATION_CLIP + (f" + {RANGE}" if given else "")


PLATEAU_M = 0.001


def plateaus(widths: np.ndarray) -> tuple[float, float]:
    """Closed and open widths of a calibration clip: the median of the frames within 1 mm
    of its 1st and 99th percentile (UMI takes the min and max, which keeps the noise of
    the single most extreme frame)."""
    w = widths[np.isfinite(widths)]
    lo_end, hi_end = np.percentile(w, [1, 99])
    lo = float(np.median(w[w <= lo_end + PLATEAU_M]))
    hi = float(np.median(w[w >= hi_end - PLATEAU_M]))
    return lo, hi


def is_calibrated(rng: GripperRange | None) -> bool:
    """Whether widths are mapped onto the gripper's own widths (a calibration with them)."""
    return rng is not None and (
        rng.actual_min_width is not None or rng.actual_max_width is not None
    ) and rng.max_width > rng.min_width  # fmt: skip


def width_meaning(rng: GripperRange | None) -> str:
    if not is_calibrated(rng):
        return (
            "raw tag-to-tag distance: the x distance of the two finger tags' centres in the "
            "camera frame (no calibration with the gripper's own closed/open widths)"
        )
    lo, hi = calibrate(np.array([rng.min_width, rng.max_width]), rng)
    return (
        f"calibrated: tag distances {rng.min_width * 1e3:.1f}-{rng.max_width * 1e3:.1f} mm "
        f"mapped linearly onto the gripper's own {lo * 1e3:.1f}-{hi * 1e3:.1f} mm"
    )


def calibrate(widths: np.ndarray, rng: GripperRange | None) -> np.ndarray:
    """Map measured widths linearly from the measured range onto the actual range."""
    if rng is None or rng.max_width <= rng.min_width:
        return widths
    lo = rng.actual_min_width if rng.actual_min_width is not None else rng.min_width
    hi = rng.actual_max_width if rng.actual_max_width is not None else rng.max_width
    return lo + (widths - rng.min_width) * (hi - lo) / (rng.max_width - rng.min_width)


def run_gripper(
    chapters: list[Chapter],
    config: GripperConfig,
    derived: Path,
    spans: list[tuple[float, float]] | None = None,
    frames: tuple[np.ndarray, np.ndarray] | None = None,
) -> GripperSummary:
    """Widths of every GoPro frame, or of the frames in `spans` (video seconds: the
    episodes), interpolated over the frames without a detection; the markers' corners
    numbered by `frames` ((video time, frame index), sorted; default: every frame of
    the chapters)."""
    rng, source = calibration(config)
    tags = TagDetections([], [], [])
    t, raw, seen = measure(chapters, config, spans, tags)
    width = calibrate(raw, rng)
    ok = np.isfinite(width)
    interp = np.interp(t, t[ok], width[ok]) if ok.any() else np.full_like(t, np.nan)
    summary = GripperSummary(
        frames=len(t),
        detected_frames=int(ok.sum()),
        detection_rate=float(ok.mean()) if len(t) else 0.0,
        both_fingers_rate=float((seen == 2).mean()) if len(t) else 0.0,
        left_id=config.left_id,
        right_id=config.right_id,
        min_width_m=float(np.nanmin(width)) if ok.any() else None,
        max_width_m=float(np.nanmax(width)) if ok.any() else None,
        calibration=rng,
        calibration_source=source,
        calibrated=is_calibrated(rng),
        width_meaning=width_meaning(rng),
    )
    buf = io.BytesIO()
    np.savez(buf, t_s=t, width_m=width, width_interp_m=interp, detected=ok)
    derived.mkdir(parents=True, exist_ok=True)
    write_atomic(derived / WIDTH_NPZ, buf.getvalue())
    if frames is None:
        times = frame_times(chapters)
        frames = (times, np.arange(len(times)))
    save_tags(derived / TAGS_NPZ, tags, frames, chapters[0].fps)
    write_atomic(derived / WIDTH_JSON, summary.model_dump_json(indent=2).encode())
    return summary


def describe(s: GripperSummary) -> str:
    return f"width in {s.detection_rate:.0%} of {s.frames} frames"


# --- stage declaration -------------------------------------------------------------------


def _config(ctx: StageContext) -> GripperConfig:
    try:
        config = find_config(ctx.session_dir)
    except GripperError as exc:
        raise StageSkipped(str(exc)) from exc
    if config is None:
        raise StageSkipped("no gripper config (raw/gripper/ or <data root>/config/gripper/)")
    return config


def _inputs(ctx: StageContext) -> list[Path]:
    return [*ctx.gopro_files, *_config(ctx).files()]


def _episode_frames(ctx: StageContext, records) -> tuple[np.ndarray, np.ndarray]:
    """(video time, frame index) of the episodes' frames, from their frame tables."""
    times, index = [np.zeros(0)], [np.zeros(0, np.int64)]
    for r in records:
        if r.frames_file is not None:
            with np.load(ctx.derived / r.frames_file) as z:
                times.append(z["gopro_t_s"])
                index.append(z["gopro_frame"].astype(np.int64))
    t, i = np.concatenate(times), np.concatenate(index)
    order = np.argsort(t, kind="stable")
    return t[order], i[order]


def _run(ctx: StageContext) -> str:
    """Widths over the episodes' GoPro frames (the only frames a dataset uses)."""
    records = read_episodes(ctx.session_dir)
    spans = [(e.gopro_start_s, e.gopro_stop_s) for e in records]
    if not spans:
        raise StageSkipped("no episodes to measure")
    ctx.progress(0.0, "finger markers")
    try:
        frames = _episode_frames(ctx, records)
        return describe(run_gripper(ctx.chapters, _config(ctx), ctx.derived, spans, frames))
    except GripperError as exc:
        raise StageSkipped(str(exc)) from exc


STAGE = Stage(
    name="gripper",
    version=2,  # 2: the markers' corners kept (gripper_tags.npz), for the exports' inpainting
    run=_run,
    inputs=_inputs,
    outputs=(WIDTH_NPZ, WIDTH_JSON, TAGS_NPZ),
    needs=("episodes",),
    description="gripper width from the finger markers, over the episodes' frames",
)
