"""Pipeline stage `imu`: the GoPro's GPMF telemetry (accelerometer, gyroscope, camera
orientation where the camera records it) in the GoPro video's time base, via
`telemetry-parser`, written to `derived/gopro_imu.npz` with a summary in
`derived/gopro_imu.json`. Also the GPMF shutter time, which the aligner uses.

The npz holds `t_s` (video seconds across chapters), `accel` (N,3) m/s^2, `gyro` (N,3)
rad/s (both in telemetry-parser's normalised camera axes), and when present `cori_t_s` and
`cori_wxyz` (M,4) camera orientation quaternions (HERO8 and later record CORI; their
times are spread over each GPMF payload, see `orientation_samples`).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from pydantic import BaseModel

from server.pipeline.derived import IMU_JSON, IMU_NPZ, save_model, save_npz
from server.pipeline.stage import Stage, StageContext, StageSkipped
from server.pipeline.video import Chapter

try:
    import telemetry_parser
except ImportError:  # no build for this Python (0.3 has wheels up to 3.12): stage skipped
    telemetry_parser = None


class ImuError(ValueError):
    """A GoPro file has no readable telemetry."""


class ImuSummary(BaseModel):
    samples: int
    rate_hz: float
    duration_s: float
    orientation_samples: int
    camera: str | None
    chapters: int


def _parser(path: Path) -> telemetry_parser.Parser:
    if telemetry_parser is None:
        raise ImuError(
            f"telemetry-parser is not installed (no build for Python {sys.version_info.major}."
            f"{sys.version_info.minor}; it has wheels for 3.11 and 3.12)"
        )
    try:
        return telemetry_parser.Parser(str(path))
    except Exception as exc:  # the Rust parser raises plain Exceptions of several kinds
        raise ImuError(f"{Path(path).name}: no readable GPMF telemetry ({exc})") from exc


def gopro_shutter_s(path: Path) -> float | None:
    """Median GPMF exposure time (SHUT) of a chapter in seconds, or None if not recorded."""
    try:
        groups = _parser(path).telemetry()
    except Exception:  # a file without telemetry (e.g. a synthetic clip) has no shutter
        return None
    values = [v for g in groups for v in g.get("Exposure", {}).get("Data", []) or []]
    values = [float(v) for v in values if isinstance(v, int | float) and v > 0]
    return float(np.median(values)) if values else None


def _chapter_imu(parser: telemetry_parser.Parser) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    samples = parser.normalized_imu() or []
    rows = [s for s in samples if s.get("gyro") is not None and s.get("accl") is not None]
    t = np.asarray([s["timestamp_ms"] for s in rows], np.float64) * 1e-3
    gyro = np.radians(np.asarray([s["gyro"] for s in rows], np.float64).reshape(-1, 3))
    accel = np.asarray([s["accl"] for s in rows], np.float64).reshape(-1, 3)
    return t, accel, gyro


def orientation_samples(groups: list[dict], duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """CORI quaternions (w, x, y, z), unit length, with times in the chapter.

    telemetry-parser gives one dict per GPMF payload without its time span; payloads are
    back to back and equally long (about 1 s), so payload i spans
    [i, i + 1] * duration / payloads and its samples are spread evenly over it.
    """
    payloads = [(g.get("CameraOrientation") or {}).get("Data") or [] for g in groups]
    span = duration_s / max(1, len(groups))
    times, quats = [], []
    for i, data in enumerate(payloads):
        q = [[d["w"], d["x"], d["y"], d["z"]] for d in data if isinstance(d, dict)]
        times.extend((i + (np.arange(len(q)) + 0.5) / max(1, len(q))) * span)
        quats.extend(q)
    q = np.asarray(quats, np.float64).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    return np.asarray(times, np.float64), q / np.where(norm > 0, norm, 1)


def extract_imu(chapters: list[Chapter]) -> tuple[dict[str, np.ndarray], str | None]:
    """Accelerometer, gyroscope (and orientation) of all chapters in video time; the camera."""
    ts, accels, gyros, cts, cqs = [], [], [], [], []
    model = None
    for chapter in chapters:
        parser = _parser(chapter.path)
        model = model or parser.model
        t, accel, gyro = _chapter_imu(parser)
        ts.append(t + chapter.start_s)
        accels.append(accel)
        gyros.append(gyro)
        ct, cq = orientation_samples(parser.telemetry(), chapter.duration_s)
        cts.append(ct + chapter.start_s)
        cqs.append(cq)
    out = {
        "t_s": np.concatenate(ts),
        "accel": np.concatenate(accels),
        "gyro": np.concatenate(gyros),
    }
    if sum(len(c) for c in cts):
        out["cori_t_s"] = np.concatenate(cts)
        out["cori_wxyz"] = np.concatenate(cqs)
    return out, model


def run_imu(chapters: list[Chapter], derived: Path) -> ImuSummary:
    """Write `gopro_imu.npz` and `gopro_imu.json` under `derived`; raises ImuError."""
    data, model = extract_imu(chapters)
    t = data["t_s"]
    if len(t) == 0:
        raise ImuError(f"{chapters[0].path.name}: the telemetry holds no IMU samples")
    duration = float(t[-1] - t[0])
    summary = ImuSummary(
        samples=len(t),
        rate_hz=(len(t) - 1) / duration if duration > 0 else 0.0,
        duration_s=duration,
        orientation_samples=len(data.get("cori_t_s", ())),
        camera=model,
        chapters=len(chapters),
    )
    save_npz(derived / IMU_NPZ, **data)
    save_model(derived / IMU_JSON, summary)
    return summary


# --- stage declaration -------------------------------------------------------------------


def _inputs(ctx: StageContext) -> list[Path]:
    if not ctx.gopro_files:
        raise StageSkipped("no GoPro video in raw/gopro")
    return list(ctx.gopro_files)


def _run(ctx: StageContext) -> str:
    ctx.progress(0.0, "reading GPMF telemetry")
    try:
        s = run_imu(ctx.chapters, ctx.derived)
    except ImuError as exc:
        raise StageSkipped(str(exc)) from exc
    return f"{s.samples} samples at {s.rate_hz:.0f} Hz"


STAGE = Stage(
    name="imu",
    version=1,
    run=_run,
    inputs=_inputs,
    outputs=(IMU_NPZ, IMU_JSON),
    description="GoPro accelerometer, gyroscope and orientation (GPMF) in video time",
)
