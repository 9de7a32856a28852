"""Gripper width benchmark (issue 13): accuracy and CPU time per frame of the corner
refinements and detection resolutions, and of UMI's algorithm, on the same frames.

    python -m bench.bench_width [--quick]

Hard set: finger tags rendered independently of the stage (`synth.finger_tags`: rays of
UMI's KB4 lens from its own gopro_intrinsics.json, UMI's 16 mm tags around 0.072 m, tilted,
down to near the image's lower edge, H.264 at 6 Mbit/s), 960x720 59.94 fps, and a 2.7K
clip for the detection resolution. Easy set: the project's own renders
(`synth.gopro_session.render_gripper_clip`). Widths are raw (no calibration) unless the row
says so. Per row: frames with a width, slope of a line fitted to measured against true
width, per-frame |error| median / p95 / max, and CPU ms per frame (detection, refinement
and pose; the decode is the floor printed alongside). The limit: the true corners through
the same undistortion and pose.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from server.pipeline.gripper import (
    ARUCO_CONFIG,
    CALIBRATION_CLIP,
    DETECT_WIDTH,
    INTRINSICS,
    RANGE,
    Fisheye,
    GripperConfig,
    GripperRange,
    _detector,
    _distort,
    _pose,
    _undistort,
    calibrate,
    calibration,
    fisheye_for,
    load_config,
    marker_positions,
    refine_corners,
    width_of,
)
from server.pipeline.video import iter_gray_frames, probe_chapters
from synth.finger_tags import MARKER_M, KB4Lens, finger_frames, render_clip
from synth.gopro_session import render_gripper_clip

UMI = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "umi"
Tags = dict[int, np.ndarray]
Method = Callable[[np.ndarray], Tags]


def umi_config(directory: Path) -> Path:
    """A config folder with UMI's aruco_config.yaml and gopro_intrinsics.json."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / ARUCO_CONFIG).write_bytes((UMI / "aruco_config.yaml").read_bytes())
    (directory / INTRINSICS).write_bytes((UMI / "gopro_intrinsics_2_7k.json").read_bytes())
    return directory


def decode(clip: Path) -> list[np.ndarray]:
    return [f.gray.copy() for f in iter_gray_frames(probe_chapters([clip]))]


def decode_ms(clip: Path) -> float:
    t0 = time.process_time()
    n = sum(1 for _ in iter_gray_frames(probe_chapters([clip])))
    return (time.process_time() - t0) / n * 1e3


# --- the methods ---------------------------------------------------------------------


def stage(config: GripperConfig, cam: Fisheye, detect_width: int = DETECT_WIDTH) -> Method:
    detector = _detector(config)
    return lambda gray: marker_positions(gray, detector, config, cam, detect_width)


def corner_method(config: GripperConfig, cam: Fisheye, refinement: str) -> Method:
    """ArUco corners refined by `refinement`, then the stage's undistortion and pose."""
    params = cv2.aruco.DetectorParameters()
    modes = {"none": 0, "aruco subpix": 1, "aruco contour": 2, "aruco apriltag": 3}
    params.cornerRefinementMethod = modes.get(refinement, 0)
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(config.dictionary), params)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)

    def run(gray: np.ndarray) -> Tags:
        corners, ids, _ = detector.detectMarkers(gray)
        out: Tags = {}
        for marker_id, c in zip([] if ids is None else ids.ravel().tolist(), corners, strict=True):
            if marker_id not in (config.left_id, config.right_id):
                continue
            pts = c.reshape(4, 2).astype(np.float32)
            if refinement == "cornerSubPix 5x5":  # the stage before issue 13
                pts = cv2.cornerSubPix(gray, pts.reshape(-1, 1, 2), (5, 5), (-1, -1), criteria)
            tvec = _pose(_undistort(pts, cam), config.size_of(marker_id))
            if tvec is not None:
                out[marker_id] = tvec
        return out

    return run


def umi_reference(config: GripperConfig, intrinsics: dict, size, refinement: int = 1) -> Method:
    """UMI's detect_localize_aruco_tags: ArUco with sub-pixel refinement, corners undistorted
    onto K (UMI's intrinsics: fy = fx, scaled by the height), a single-marker pose
    (estimatePoseSingleMarkers = solvePnP ITERATIVE on the centred square)."""
    i = intrinsics["intrinsics"]
    ih, iw = intrinsics["image_height"], intrinsics["image_width"]
    ow, oh = size
    f = i["focal_length"] / ih * oh
    cx = (i["principal_pt_x"] - iw / 2) / ih * oh + ow / 2
    cy = i["principal_pt_y"] / ih * oh
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    D = np.array([[i[f"radial_distortion_{k}"]] for k in range(1, 5)])
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = refinement
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(config.dictionary), params)

    def run(gray: np.ndarray) -> Tags:
        corners, ids, _ = detector.detectMarkers(gray)
        out: Tags = {}
        for marker_id, c in zip([] if ids is None else ids.ravel().tolist(), corners, strict=True):
            size_m = config.size_of(marker_id)
            if size_m is None:
                continue
            und = cv2.fisheye.undistortPoints(c.astype(np.float64), K, D, P=K)
            s = size_m / 2
            obj = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]], np.float64)
            ok, _, tvec = cv2.solvePnP(obj, und.reshape(4, 2), K, np.zeros(5))
            if ok:
                out[marker_id] = tvec.ravel()
        return out

    return run


# --- measuring -------------------------------------------------------------------------


def score(
    method: Method,
    grays: list[np.ndarray],
    truth: np.ndarray,
    config: GripperConfig,
    rng: GripperRange | None = None,
) -> dict:
    widths, t0 = [], time.process_time()
    for gray in grays:
        w, _ = width_of(method(gray), config)
        widths.append(np.nan if w is None else w)
    ms = (time.process_time() - t0) / len(grays) * 1e3
    widths = calibrate(np.asarray(widths), rng)
    ok = np.isfinite(widths)
    err = np.abs(widths - truth)[ok] * 1e3
    slope = np.polyfit(truth[ok], widths[ok], 1)[0] if ok.sum() > 1 else np.nan
    return {
        "seen": ok.mean(),
        "slope": slope,
        "median": np.median(err),
        "p95": np.percentile(err, 95),
        "max": err.max(),
        "ms": ms,
    }


def limit(frames, lens: KB4Lens, cam: Fisheye, config: GripperConfig) -> float:
    """Largest width error (mm) of the true corners through the stage's undistortion/pose."""
    s = MARKER_M / 2
    square = np.array([[-s, -s], [s, -s], [s, s], [-s, s]])
    worst = 0.0
    for f in frames:
        tags = {
            t.marker_id: _pose(
                _undistort(lens.project(t.centre + square @ t.rotation[:, :2].T), cam), MARKER_M
            )
            for t in f.tags
        }
        w, _ = width_of(tags, config)
        worst = max(worst, abs(w - f.width_m) * 1e3)
    return worst


def print_row(name: str, r: dict) -> None:
    print(
        f"  {name:34s} {r['seen']:6.1%} {r['slope']:8.4f} {r['median']:7.3f} {r['p95']:7.3f} "
        f"{r['max']:7.3f} {r['ms']:7.1f}",
        flush=True,
    )


HEADER = f"  {'method':34s} {'seen':>6s} {'slope':>8s} {'med mm':>7s} {'p95 mm':>7s} " + (
    f"{'max mm':>7s} {'ms/fr':>7s}"
)


def corner_rows(config: GripperConfig, cam: Fisheye, grays, frames, lens: KB4Lens) -> None:
    """Corner error (px) of each refinement against the true corners of the hard set."""
    s = MARKER_M / 2
    square = np.array([[-s, -s], [s, -s], [s, s], [-s, s]])
    truth = {
        (i, t.marker_id): lens.project(t.centre + square @ t.rotation[:, :2].T)
        for i, f in enumerate(frames)
        for t in f.tags
    }
    print(f"  {'corners':34s} {'median px':>9s} {'p95 px':>7s} {'outward px':>10s}")
    for name in ("cornerSubPix 5x5", "none", "aruco subpix", "aruco contour", "aruco apriltag",
                 "stage (edge lines)"):  # fmt: skip
        errors, outward = [], []
        for i, gray in enumerate(grays):
            for marker_id, c in corners_of(config, cam, name, gray):
                true = truth.get((i, marker_id))
                if true is None:
                    continue
                k = np.argmin([np.abs(np.roll(true, -j, 0) - c).sum() for j in range(4)])
                true = np.roll(true, -k, 0)
                radial = true - true.mean(0)
                radial /= np.linalg.norm(radial, axis=1, keepdims=True)
                errors.append(np.linalg.norm(c - true, axis=1))
                outward.append(((c - true) * radial).sum(1))
        e, o = np.concatenate(errors), np.concatenate(outward)
        print(f"  {name:34s} {np.median(e):9.3f} {np.percentile(e, 95):7.3f} {o.mean():+10.3f}")


def corners_of(config: GripperConfig, cam: Fisheye, name: str, gray: np.ndarray):
    """(id, corners px) of the finger markers found with refinement `name`."""
    params = cv2.aruco.DetectorParameters()
    modes = {"aruco subpix": 1, "aruco contour": 2, "aruco apriltag": 3}
    params.cornerRefinementMethod = modes.get(name, 0)
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(config.dictionary), params)
    corners, ids, _ = detector.detectMarkers(gray)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    for marker_id, c in zip([] if ids is None else ids.ravel().tolist(), corners, strict=True):
        pts = c.reshape(4, 2).astype(np.float32)
        if name == "cornerSubPix 5x5":
            pts = cv2.cornerSubPix(gray, pts.reshape(-1, 1, 2), (5, 5), (-1, -1), criteria)
        elif name.startswith("stage"):
            norm = refine_corners(gray, pts.astype(np.float64), cam)
            if norm is None:
                continue
            pts = _distort(norm, cam)
        yield marker_id, pts.reshape(4, 2).astype(np.float64)


def hard_rows(config: GripperConfig, intrinsics: dict, grays, truth, size, cal) -> None:
    cam = fisheye_for(intrinsics, size)
    print(HEADER)
    print_row("stage (edge lines, IPPE)", score(stage(config, cam), grays, truth, config))
    print_row("stage + calibration", score(stage(config, cam), grays, truth, config, cal))
    for w in (720, 640):
        r = score(stage(config, cam, w), grays, truth, config)
        print_row(f"stage, detect at {w} px wide", r)
    for refinement in ("cornerSubPix 5x5", "none", "aruco subpix", "aruco contour"):
        name = f"{refinement} + IPPE" + (" (old stage)" if "5x5" in refinement else "")
        print_row(name, score(corner_method(config, cam, refinement), grays, truth, config))
    print_row(
        "aruco apriltag + IPPE",
        score(corner_method(config, cam, "aruco apriltag"), grays, truth, config),
    )
    print_row(
        "UMI (aruco subpix)", score(umi_reference(config, intrinsics, size), grays, truth, config)
    )
    print_row(
        "UMI with apriltag refinement",
        score(umi_reference(config, intrinsics, size, 3), grays, truth, config),
    )


VARIANTS = (  # label, finger_frames options, render options
    ("white margins 0.75-0.9 modules", {"margin_modules": (0.75, 0.9)}, {}),
    ("white margins 2.5-3 modules", {"margin_modules": (2.5, 3.0)}, {}),
    ("white fingers (no dark surround)", {}, {"finger": 225.0}),
    ("blur sigma 1.2 px", {}, {"blur_px": 1.2}),
    ("sharp (sigma 0.3 px), 2 Mbit/s", {}, {"blur_px": 0.3, "bitrate": 2_000_000}),
    ("facing the camera, 20-40 mm low", {"y_m": (0.02, 0.04), "tilt_deg": 0.0}, {}),
)


def variant_rows(config: GripperConfig, intrinsics: dict, root: Path, n: int) -> None:
    """The stage, the stage before and UMI's algorithm on variants of the hard set."""
    size = (960, 720)
    cam, lens = fisheye_for(intrinsics, size), KB4Lens.from_openicc(intrinsics, size)
    print(f"  {'variant':34s} {'method':>12s} {'seen':>6s} {'slope':>8s} {'med mm':>7s} "
          f"{'max mm':>7s}")  # fmt: skip
    for label, frame_options, render_options in VARIANTS:
        frames = finger_frames(n, seed=41, **frame_options)
        truth = render_clip(root / "variant.mp4", frames, lens, seed=5, supersample=4,
                            **render_options)  # fmt: skip
        grays = decode(root / "variant.mp4")
        methods = {
            "stage": stage(config, cam),
            "before": corner_method(config, cam, "cornerSubPix 5x5"),
            "UMI": umi_reference(config, intrinsics, size),
        }
        for name, method in methods.items():
            r = score(method, grays, truth, config)
            print(f"  {label:34s} {name:>12s} {r['seen']:6.1%} {r['slope']:8.4f} "
                  f"{r['median']:7.3f} {r['max']:7.3f}", flush=True)  # fmt: skip


def calibration_range(lens: KB4Lens, directory: Path, seed: int) -> GripperRange:
    """The stage's calibration from a hard-set clip of the gripper closed and open (8 frames
    each) and a gripper_range.json giving the true closed/open widths."""
    closed = finger_frames(8, seed, widths_m=(0.025, 0.025))
    opened = finger_frames(8, seed + 1, widths_m=(0.09, 0.09))
    render_clip(directory / CALIBRATION_CLIP, closed + opened, lens, seed=seed)
    actual = {"actual_min_width": 0.025, "actual_max_width": 0.09}
    (directory / RANGE).write_text(json.dumps(actual))
    rng, _ = calibration(load_config(directory))
    return rng


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer frames")
    args = ap.parse_args(argv if argv is not None else [])
    n = 40 if args.quick else 120
    intrinsics = json.loads((UMI / "gopro_intrinsics_2_7k.json").read_text())
    size = (960, 720)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        config = load_config(umi_config(root / "config"))
        cam = fisheye_for(intrinsics, size)
        lens = KB4Lens.from_openicc(intrinsics, size)
        frames = finger_frames(n, seed=7)
        truth = render_clip(root / "hard.mp4", frames, lens, seed=1)
        grays = decode(root / "hard.mp4")
        cal = calibration_range(lens, umi_config(root / "calibrated"), seed=70)
        print(
            f"hard set: {n} frames 960x720, 6 Mbit/s H.264; decode "
            f"{decode_ms(root / 'hard.mp4'):.1f}"
            f" ms/frame; limit (true corners): {limit(frames, lens, cam, config):.1e} mm"
        )
        hard_rows(config, intrinsics, grays, truth, size, cal)
        corner_rows(config, cam, grays, frames, lens)

        m = n // 3
        print(f"\nvariants of the hard set, {m - 10} frames each (4x supersampled):")
        variant_rows(config, intrinsics, root, m - 10)

        umi_lens = KB4Lens.from_openicc(intrinsics, size, aspect=False)
        truth_u = render_clip(root / "umi.mp4", finger_frames(m, seed=8), umi_lens, seed=2)
        print(f"\nhard set, lens rendered as UMI reads the JSON (fy = fx), {m} frames:")
        print(HEADER)
        r = score(stage(config, cam), decode(root / "umi.mp4"), truth_u, config)
        print_row("stage (reads aspect_ratio)", r)

        big = (2704, 2028)
        cam_big = fisheye_for(intrinsics, big)
        lens_big = KB4Lens.from_openicc(intrinsics, big)
        truth_b = render_clip(
            root / "big.mp4",
            finger_frames(m, seed=9),
            lens_big,
            seed=3,
            supersample=3,
            bitrate=60_000_000,
        )
        grays_b = decode(root / "big.mp4")
        print(
            f"\nhard set at 2704x2028, 60 Mbit/s, {m} frames; decode "
            f"{decode_ms(root / 'big.mp4'):.1f} ms/frame:"
        )
        print(HEADER)
        for w in (2704, 1400, 960):
            r = score(stage(config, cam_big, w), grays_b, truth_b, config)
            print_row(f"stage, detect at {w} px wide", r)
        print_row(
            "UMI (aruco subpix, full res)",
            score(umi_reference(config, intrinsics, big), grays_b, truth_b, config),
        )

        easy = list(np.linspace(0.02, 0.09, m))
        (clip,) = render_gripper_clip(root / "easy", easy, cam)
        grays_e = decode(clip)
        truth_e = np.array(easy)
        print(f"\neasy set (the project's renders), {m} frames 960x720:")
        print(HEADER)
        print_row("stage (edge lines, IPPE)", score(stage(config, cam), grays_e, truth_e, config))
        print_row(
            "cornerSubPix 5x5 + IPPE (old stage)",
            score(corner_method(config, cam, "cornerSubPix 5x5"), grays_e, truth_e, config),
        )
        print_row(
            "UMI (aruco subpix)",
            score(umi_reference(config, intrinsics, size), grays_e, truth_e, config),
        )


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
