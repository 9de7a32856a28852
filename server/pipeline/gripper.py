"""Pipeline stage `gripper`: gripper width from the finger markers in the GoPro video, as UMI
computes it.

Config (UMI's formats, accepted as they are), looked up in `raw/gripper/` of the session,
then in `<data root>/config/gripper/`:

- `aruco_config.yaml`: `aruco_dict: {predefined: DICT_4X4_50}`, `marker_size_map` (metres,
  per id, with `default`); optional `gripper_id` (fingers are ids 6g and 6g+1),
  `nominal_z` and `z_tolerance` (metres, UMI's depth filter, default 0.072 +- 0.008);
- `gopro_intrinsics.json`: OpenICC fisheye intrinsics, scaled to the video's resolution;
- `gripper_range.json` (UMI's calibration output: `min_width`, `max_width`) or a
  calibration clip `calibration.mp4` (the gripper closed and opened fully) to measure it.

Each marker's pose comes from its undistorted corners (IPPE square); the width is the x
distance of the two finger markers, or twice the x offset of the one seen. Widths are
mapped through the calibration range, interpolated over frames without a detection, and
the detection rate is reported. Output: `derived/gripper_width.npz` (`t_s`, `width_m` raw
with NaN where not detected, `width_interp_m`, `detected`) and `derived/gripper_width.json`.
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

from server.pipeline.derived import GRIPPER_WIDTH_JSON as WIDTH_JSON
from server.pipeline.derived import GRIPPER_WIDTH_NPZ as WIDTH_NPZ
from server.pipeline.episodes import read_episodes
from server.pipeline.stage import Stage, StageContext, StageSkipped
from server.pipeline.video import Chapter, iter_gray_frames, probe_chapters
from shared.manifest import write_atomic

ARUCO_CONFIG = "aruco_config.yaml"
INTRINSICS = "gopro_intrinsics.json"
RANGE = "gripper_range.json"
CALIBRATION_CLIP = "calibration.mp4"
DETECT_WIDTH = 1400  # finger markers are small: detect at about half of 2.7K, refine at full


class GripperError(ValueError):
    """The gripper config or calibration is missing or malformed."""


class GripperRange(BaseModel):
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
    params = cv2.aruco.DetectorParameters()
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(config.dictionary), params)


def marker_positions(
    gray: np.ndarray, detector: cv2.aruco.ArucoDetector, config: GripperConfig, cam: Fisheye
) -> dict[int, np.ndarray]:
    """Marker id -> tvec (m, camera frame) for every configured marker in the frame."""
    h, w = gray.shape
    scale = min(1.0, DETECT_WIDTH / w)
    small = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    corners, ids, _ = detector.detectMarkers(small if scale < 1 else gray)
    out: dict[int, np.ndarray] = {}
    if ids is None:
        return out
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    for marker_id, c in zip(ids.ravel().tolist(), corners, strict=True):
        size = config.size_of(marker_id)
        if size is None or marker_id not in (config.left_id, config.right_id):
            continue
        pts = (c.reshape(4, 2) / scale).astype(np.float32)
        pts = cv2.cornerSubPix(gray, pts.reshape(-1, 1, 2), (5, 5), (-1, -1), criteria)
        tvec = _pose(pts.reshape(1, 4, 2), size, cam)
        if tvec is not None:
            out[marker_id] = tvec
    return out


def _pose(corners: np.ndarray, size: float, cam: Fisheye) -> np.ndarray | None:
    norm = cv2.fisheye.undistortPoints(corners.astype(np.float64), cam.K, cam.D)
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


def measure(
    chapters: list[Chapter], config: GripperConfig, spans: list[tuple[float, float]] | None = None
) -> tuple[np.ndarray, ...]:
    """(t_s, raw width m with NaN, fingers seen per frame) over every frame (in `spans`)."""
    cam = fisheye_for(config.intrinsics, (chapters[0].width, chapters[0].height))
    detector = _detector(config)
    ts, widths, seen = [], [], []
    for frame in iter_gray_frames(chapters, spans=spans):
        width, n = width_of(marker_positions(frame.gray, detector, config, cam), config)
        ts.append(frame.time_s)
        widths.append(np.nan if width is None else width)
        seen.append(n)
    return np.asarray(ts), np.asarray(widths), np.asarray(seen, np.int8)


def calibration(config: GripperConfig) -> tuple[GripperRange | None, str]:
    """The calibrated range: gripper_range.json, else measured from calibration.mp4."""
    path = config.directory / RANGE
    if path.exists():
        try:
            return GripperRange.model_validate_json(path.read_bytes()), RANGE
        except ValueError as exc:
            raise GripperError(f"{path}: {exc}") from exc
    clip = config.directory / CALIBRATION_CLIP
    if clip.exists():
        _, widths, _ = measure(probe_chapters([clip]), config)
        if np.isfinite(widths).sum() < 2:
            raise GripperError(f"{clip}: the finger markers are not seen in the calibration clip")
        return GripperRange(
            min_width=float(np.nanmin(widths)), max_width=float(np.nanmax(widths))
        ), CALIBRATION_CLIP
    return None, "none (raw widths)"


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
) -> GripperSummary:
    """Widths of every GoPro frame, or of the frames in `spans` (video seconds: the
    episodes), interpolated over the frames without a detection."""
    rng, source = calibration(config)
    t, raw, seen = measure(chapters, config, spans)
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
    )
    buf = io.BytesIO()
    np.savez(buf, t_s=t, width_m=width, width_interp_m=interp, detected=ok)
    derived.mkdir(parents=True, exist_ok=True)
    write_atomic(derived / WIDTH_NPZ, buf.getvalue())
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


def _run(ctx: StageContext) -> str:
    """Widths over the episodes' GoPro frames (the only frames a dataset uses)."""
    spans = [(e.gopro_start_s, e.gopro_stop_s) for e in read_episodes(ctx.session_dir)]
    if not spans:
        raise StageSkipped("no episodes to measure")
    ctx.progress(0.0, "finger markers")
    try:
        return describe(run_gripper(ctx.chapters, _config(ctx), ctx.derived, spans))
    except GripperError as exc:
        raise StageSkipped(str(exc)) from exc


STAGE = Stage(
    name="gripper",
    version=1,
    run=_run,
    inputs=_inputs,
    outputs=(WIDTH_NPZ, WIDTH_JSON),
    needs=("episodes",),
    description="gripper width from the finger markers, over the episodes' frames",
)
