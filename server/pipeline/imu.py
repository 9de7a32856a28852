"""Pipeline stage `imu`: the GoPro's GPMF telemetry (accelerometer, gyroscope, camera
orientation where the camera records it) in the GoPro video's time base, via
`telemetry-parser`, written to `derived/gopro_imu.npz` with a summary in
`derived/gopro_imu.json`. Also the GPMF shutter time, which the aligner uses.

The npz holds `t_s` (video seconds across chapters), `accel` (N,3) m/s^2, `gyro` (N,3)
rad/s (both in telemetry-parser's normalised camera axes), and when present `cori_t_s` and
`cori_wxyz` (M,4) camera orientation quaternions.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import telemetry_parser
from pydantic import BaseModel

from server.pipeline.video import Chapter
from shared.manifest import write_atomic

IMU_NPZ = "gopro_imu.npz"
IMU_JSON = "gopro_imu.json"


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


def _chapter_imu(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    samples = _parser(path).normalized_imu() or []
    rows = [s for s in samples if s.get("gyro") is not None and s.get("accl") is not None]
    t = np.asarray([s["timestamp_ms"] for s in rows], np.float64) * 1e-3
    gyro = np.radians(np.asarray([s["gyro"] for s in rows], np.float64).reshape(-1, 3))
    accel = np.asarray([s["accl"] for s in rows], np.float64).reshape(-1, 3)
    return t, accel, gyro


def _chapter_orientation(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """CORI quaternions (w, x, y, z) with times spread over their GPMF payload's span."""
    times, quats = [], []
    for group in _parser(path).telemetry():
        cori = next((v for k, v in group.items() if "orientation" in k.lower()), None)
        data = (cori or {}).get("Data") or []
        q = [[d.get("w"), d.get("x"), d.get("y"), d.get("z")] for d in data if isinstance(d, dict)]
        span = (cori or {}).get("TimestampMs"), (cori or {}).get("DurationMs")
        if q and all(isinstance(x, int | float) for x in span):
            t0, dur = span
            times.extend((t0 + dur * np.arange(len(q)) / len(q)) * 1e-3)
            quats.extend(q)
    return np.asarray(times, np.float64), np.asarray(quats, np.float64).reshape(-1, 4)


def extract_imu(chapters: list[Chapter]) -> dict[str, np.ndarray]:
    """Accelerometer, gyroscope (and orientation) of all chapters in video time."""
    ts, accels, gyros, cts, cqs = [], [], [], [], []
    for chapter in chapters:
        t, accel, gyro = _chapter_imu(chapter.path)
        ts.append(t + chapter.start_s)
        accels.append(accel)
        gyros.append(gyro)
        ct, cq = _chapter_orientation(chapter.path)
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
    return out


def run_imu(chapters: list[Chapter], derived: Path) -> ImuSummary:
    """Write `gopro_imu.npz` and `gopro_imu.json` under `derived`; raises ImuError."""
    data = extract_imu(chapters)
    t = data["t_s"]
    if len(t) == 0:
        raise ImuError(f"{chapters[0].path.name}: the telemetry holds no IMU samples")
    duration = float(t[-1] - t[0])
    summary = ImuSummary(
        samples=len(t),
        rate_hz=(len(t) - 1) / duration if duration > 0 else 0.0,
        duration_s=duration,
        orientation_samples=len(data.get("cori_t_s", ())),
        camera=_parser(chapters[0].path).model,
        chapters=len(chapters),
    )
    buf = io.BytesIO()
    np.savez(buf, **data)
    derived.mkdir(parents=True, exist_ok=True)
    write_atomic(derived / IMU_NPZ, buf.getvalue())
    write_atomic(derived / IMU_JSON, summary.model_dump_json(indent=2).encode())
    return summary
