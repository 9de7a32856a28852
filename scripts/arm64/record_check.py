"""A 10 s recording from synthetic cameras with the button and LED on gpiozero's mock pins,
then the session checks (run by `make test-arm64` inside the arm64 root; runs on x86 too).

Checks: the manifest parses; every segment is a complete MCAP file whose SHA-256 and size
are the manifest's; each stream's frames in the MCAP equal the manifest's count, in time
order, spanning the recording, every frame missing from the timestamps counted as a drop;
both episodes are closed and their marks are in the MCAP; the session ended cleanly.
Prints one JSON line of figures; exits 1 with the failed check.

    python scripts/arm64/record_check.py WORKDIR [--seconds 10]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

from gpiozero.pins.mock import MockFactory

from device.config import parse_config
from device.controls import Controls
from device.recorder import Recorder
from shared.manifest import read_manifest
from shared.mcapio import file_sha256, is_complete, read_episode_events, read_session_images

STREAMS = ("sync", "tactile_left", "tactile_right")
FPS = 30


def record(workdir: Path, seconds: float) -> Path:
    config = parse_config(
        {
            "device_id": "arm64-check",
            "start_session_at_boot": True,
            "data_dir": str(workdir / "data"),
            "cameras": [{"name": n, "source": "synthetic", "fps": FPS} for n in STREAMS],
            "thresholds": {"free_space_floor": 0, "free_space_warn": 0, "debounce_s": 0.02},
        }
    )
    pins = MockFactory()
    recorder = Recorder(config, write_status_file=False)
    controls = Controls(config, pin_factory=pins)
    controls.attach(recorder)
    button = pins.pin(config.pins.button)

    def press() -> None:
        button.drive_low()
        time.sleep(0.12)
        button.drive_high()
        time.sleep(0.1)

    recorder.start()
    _wait(lambda: recorder.session is not None, 60, "a session")
    session_dir = recorder.session.dir
    for _ in range(2):  # two episodes of about a third of the time each
        press()
        time.sleep(seconds / 3)
        press()
        time.sleep(seconds / 6)
    recorder.shutdown()
    controls.close()
    return session_dir


def _wait(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise SystemExit(f"timed out waiting for {what}")
        time.sleep(0.02)


def check(session_dir: Path, seconds: float) -> dict:
    manifest = read_manifest(session_dir)
    failures = []
    for seg in manifest.segments:
        path = session_dir / seg.file
        if not is_complete(path):
            failures.append(f"{seg.file} is not a complete MCAP file")
        elif (file_sha256(path), path.stat().st_size) != (seg.sha256, seg.bytes):
            failures.append(f"{seg.file}: SHA-256 or size differs from the manifest")
    rates = {}
    for stream in manifest.streams:
        times = [f.log_time_ns for f in read_session_images(session_dir, stream.topic)]
        if len(times) != stream.frames:
            failures.append(f"{stream.name}: {len(times)} frames, manifest {stream.frames}")
        if times != sorted(times):
            failures.append(f"{stream.name}: frames out of time order")
        span_s = (times[-1] - times[0]) / 1e9 if len(times) > 1 else 0.0
        rates[stream.name] = round((len(times) - 1) / span_s, 1) if span_s else 0.0
        if span_s < 0.8 * seconds:
            failures.append(f"{stream.name}: frames span only {span_s:.1f} s")
        # A slow machine (qemu) may not keep up: frames are then dropped, as a camera driver
        # drops them, but every one lost must be counted in the manifest.
        steps = [round((b - a) * stream.fps / 1e9) for a, b in zip(times, times[1:], strict=False)]
        holes = sum(step - 1 for step in steps if step > 1)
        if holes > stream.drops:
            failures.append(f"{stream.name}: {holes} frames missing, {stream.drops} counted")
    if len(manifest.episodes) != 2 or any(e.stop_ns is None for e in manifest.episodes):
        failures.append(f"episodes not both closed: {manifest.episodes}")
    marks = sum(len(read_episode_events(session_dir / s.file)) for s in manifest.segments)
    if marks != 2 * len(manifest.episodes):
        failures.append(f"{marks} episode marks in the MCAP for {len(manifest.episodes)} episodes")
    if manifest.ended_at is None or manifest.end_reason != "shutdown":
        failures.append(f"session not closed cleanly: {manifest.end_reason}")
    return {
        "machine": platform.machine(),
        "python": platform.python_version(),
        "session": manifest.session_id,
        "segments": len(manifest.segments),
        "frames": {s.name: s.frames for s in manifest.streams},
        "drops": {s.name: s.drops for s in manifest.streams},
        "fps": rates,
        "failures": failures,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("workdir", type=Path)
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    result = check(record(args.workdir, args.seconds), args.seconds)
    print(json.dumps(result))
    if result["failures"]:
        print("session check failed: " + "; ".join(result["failures"]), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
