"""Latency calibration benchmark (issue 12): how close `calibrate-latency`'s offsets come to
the true lags of synthetic cameras, and its CPU time per frame.

    python -m bench.bench_latency [--trials 5] [--seconds 30]

Per trial: a sync camera (640x480, 10 ms exposure, filmed at its 29.5 fps phase rate) and
two tactile cameras (640x480, 30 fps, exposure known and random in 8-33 ms, or not in the
config: then the whole frame period), each with a random true lag and +-0.3 ms uniform
timestamp jitter, sensor noise, JPEG at quality 85; each films its own random marker
schedule on the virtual screen (the draw times exact: no display). Printed: each tactile
camera's error against its true lag relative to the sync camera's, the sd the command
reports, and the limit of the one-marker-in-one-frame method it replaces (a frame period).
"""

from __future__ import annotations

import argparse
import os
import random
import time

import numpy as np

from device.calibrate import VirtualScreen, calibrate_camera
from device.config import parse_config
from shared.clock import SessionClock

JITTER_NS = 300_000


def trial(index: int, seconds: float, rng: random.Random) -> list[tuple]:
    lags = {"sync": rng.uniform(0, 5e6)}
    cameras = [{"name": "sync", "source": "synthetic", "pattern": "sync", "exposure_us": 10_000}]
    for name in ("tactile_left", "tactile_right"):
        lags[name] = rng.uniform(-5e6, 20e6)
        exposure = None if rng.random() < 1 / 3 else rng.randint(8_000, 33_000)
        cameras.append(
            {"name": name, "source": "synthetic", "pattern": "sync", "exposure_us": exposure}
        )
    for c in cameras:
        c["synthetic_latency_ns"] = round(lags[c["name"]])
    config = parse_config({"cameras": cameras})
    clock = SessionClock.start()
    results, cpu = {}, 0.0
    for i, camera in enumerate(config.cameras):
        t0 = time.process_time()
        results[camera.name] = calibrate_camera(
            camera, 3 * index + i, VirtualScreen(), seconds, clock, {"jitter_ns": JITTER_NS}
        )
        cpu += time.process_time() - t0
    frames = sum(r.frames for r in results.values())
    rows = []
    ref = results["sync"].fit
    for camera in config.cameras[1:]:
        fit = results[camera.name].fit
        true_mid_lag = lags[camera.name] - (0 if camera.exposure_us else 1e9 / camera.fps / 2)
        truth = true_mid_lag - lags["sync"]
        got = fit.offset_ns - ref.offset_ns
        sd = (fit.sd_ns**2 + ref.sd_ns**2) ** 0.5
        rows.append((camera.name, camera.exposure_us, truth, got, sd, fit.blends, ref.blends))
    return rows, cpu / frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=30.0)
    args = ap.parse_args([] if __name__ != "__main__" else None)
    rng = random.Random(12)
    errors, sds, per_frame = [], [], []
    print(f"calibrate-latency on synthetic cameras: {args.trials} trials, {args.seconds:g} s "
          f"per camera, cpus {os.cpu_count()}, load average {os.getloadavg()[0]:.1f}")  # fmt: skip
    print(f"{'trial':>5} {'camera':14} {'exp ms':>6} {'true ms':>8} {'got ms':>8} "
          f"{'err ms':>7} {'sd ms':>6} {'blends':>6} {'sync bl':>7}")  # fmt: skip
    for k in range(args.trials):
        rows, cpu = trial(k, args.seconds, rng)
        per_frame.append(cpu)
        for name, exposure, truth, got, sd, blends, ref_blends in rows:
            errors.append(got - truth)
            sds.append(sd)
            exp = f"{exposure / 1000:.1f}" if exposure else "-"
            e_ms = (got - truth) / 1e6
            print(f"{k:>5} {name:14} {exp:>6} {truth / 1e6:8.3f} {got / 1e6:8.3f} "
                  f"{e_ms:7.3f} {sd / 1e6:6.3f} {blends:>6} {ref_blends:>7}")  # fmt: skip
    err = np.abs(np.asarray(errors)) / 1e6
    z = np.abs(np.asarray(errors)) / np.asarray(sds)
    print(f"|error| median {np.median(err):.3f} ms, worst {err.max():.3f} ms over {len(err)} "
          f"cameras; reported sd median {np.median(sds) / 1e6:.3f} ms, worst |error|/sd "
          f"{z.max():.1f}")  # fmt: skip
    print(f"limit of one marker in one frame (ViTaMIn-B): a frame period, {1e3 / 30:.1f} ms; "
          f"CPU per frame (render + encode + decode + detect + fit) "
          f"{1e3 * np.median(per_frame):.1f} ms; load {os.getloadavg()[0]:.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
