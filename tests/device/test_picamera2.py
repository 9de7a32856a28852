"""The picamera2 adapter against a recorded sequence of picamera2's documented calls.

`FakePicamera2` replays per-request metadata (SensorTimestamp on CLOCK_BOOTTIME,
ExposureTime, FrameDuration) and pixel arrays, and records every call made on it.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import simplejpeg

from device.sources.base import SourceGone, boottime_minus_monotonic_ns
from device.sources.picamera2 import Picamera2Source
from shared.clock import SessionClock

FRAME_US = 33_333


class FakeRequest:
    def __init__(self, camera: FakePicamera2, metadata: dict, pixels: np.ndarray) -> None:
        self.camera, self.metadata, self.pixels = camera, metadata, pixels

    def get_metadata(self) -> dict:
        self.camera.calls.append("request.get_metadata")
        return dict(self.metadata)

    def make_array(self, name: str) -> np.ndarray:
        self.camera.calls.append(f"request.make_array({name})")
        return self.pixels

    def release(self) -> None:
        self.camera.calls.append("request.release")


class FakePicamera2:
    """Replays `recording`: a list of (metadata, BGR pixels), then fails like a dead camera."""

    recording: list[tuple[dict, np.ndarray]] = []
    instances: list[FakePicamera2] = []

    def __init__(self, camera_num: int = 0) -> None:
        self.calls = [f"Picamera2({camera_num})"]
        self._requests = iter(self.recording)
        FakePicamera2.instances.append(self)

    def create_video_configuration(self, main: dict, buffer_count: int, controls: dict) -> dict:
        self.calls.append("create_video_configuration")
        self.config = {"main": main, "buffer_count": buffer_count, "controls": controls}
        return self.config

    def configure(self, config: dict) -> None:
        self.calls.append("configure")

    def start(self) -> None:
        self.calls.append("start")

    def set_controls(self, controls: dict) -> None:
        self.calls.append(f"set_controls({controls})")

    def capture_request(self) -> FakeRequest:
        self.calls.append("capture_request")
        try:
            metadata, pixels = next(self._requests)
        except StopIteration:
            raise RuntimeError("Camera frontend has timed out!") from None
        return FakeRequest(self, metadata, pixels)

    def stop(self) -> None:
        self.calls.append("stop")

    def close(self) -> None:
        self.calls.append("close")


def _recording(boot_ns: int, skip: int) -> list[tuple[dict, np.ndarray]]:
    frames = []
    red_bgr = np.zeros((480, 640, 3), np.uint8)
    red_bgr[..., 2] = 255  # picamera2 "RGB888" is B, G, R in memory
    for k in range(8):
        if k == skip:
            continue  # the pipeline dropped this frame
        metadata = {
            "SensorTimestamp": boot_ns + k * FRAME_US * 1000,
            "ExposureTime": 1998,
            "FrameDuration": FRAME_US,
            "AnalogueGain": 2.0,
        }
        frames.append((metadata, red_bgr))
    return frames


def test_adapter_follows_picamera2_api_and_converts_timestamps():
    clock = SessionClock.start()
    boot_ns = time.clock_gettime_ns(time.CLOCK_BOOTTIME)
    FakePicamera2.recording = _recording(boot_ns, skip=5)
    FakePicamera2.instances = []
    source = Picamera2Source(
        "sync", 0, 640, 480, 30, clock, exposure_us=2000, picamera2_class=FakePicamera2
    )
    source.open()
    frames = []
    with pytest.raises(SourceGone, match="timed out"):
        for frame in source.frames():
            frames.append(frame)
    source.close()
    cam = FakePicamera2.instances[0]
    assert cam.calls[:4] == ["Picamera2(0)", "create_video_configuration", "configure", "start"]
    per_request = [
        "capture_request",
        "request.get_metadata",
        "request.make_array(main)",
        "request.release",
    ]
    assert cam.calls[4:8] == per_request and cam.calls[-2:] == ["stop", "close"]
    assert cam.calls.count("request.release") == 7  # every request given back
    assert cam.config["main"] == {"size": (640, 480), "format": "RGB888"}
    assert cam.config["controls"] == {
        "FrameDurationLimits": (FRAME_US, FRAME_US),
        "AeEnable": False,
        "ExposureTime": 2000,
    }
    assert [f.seq for f in frames] == [0, 1, 2, 3, 4, 6, 7]  # the dropped frame is a gap
    offset = boottime_minus_monotonic_ns()
    for frame, (metadata, _) in zip(frames, FakePicamera2.recording, strict=True):
        expected = clock.from_monotonic_ns(metadata["SensorTimestamp"] - offset)
        assert abs(frame.t_ns - expected) < 1_000_000  # BOOTTIME -> MONOTONIC -> session
        assert frame.exposure_us == 1998
    rgb = simplejpeg.decode_jpeg(frames[0].jpeg, colorspace="RGB")
    assert rgb.shape == (480, 640, 3)
    assert rgb[..., 0].mean() > 240 and rgb[..., 2].mean() < 15  # red stays red


def test_frame_rate_changes_through_frame_duration_limits():
    """Before `open()` the rate goes into the configuration; while streaming into
    `set_controls` (what the recorder does at each sync phase's start and end)."""
    FakePicamera2.recording = _recording(time.clock_gettime_ns(time.CLOCK_BOOTTIME), skip=-1)
    FakePicamera2.instances = []
    clock = SessionClock.start()
    source = Picamera2Source("sync", 0, 640, 480, 30, clock, picamera2_class=FakePicamera2)
    assert source.set_frame_rate(29.5)
    source.open()
    cam = FakePicamera2.instances[0]
    assert cam.config["controls"] == {"FrameDurationLimits": (33898, 33898)}
    assert source.set_frame_rate(30.0)
    assert cam.calls[-1] == "set_controls({'FrameDurationLimits': (33333, 33333)})"
    source.close()


def test_missing_picamera2_is_a_clear_error(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_picamera2(name, *args, **kwargs):
        if name == "picamera2":
            raise ImportError("No module named 'picamera2'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_picamera2)
    source = Picamera2Source("sync", 0, 640, 480, 30, SessionClock.start())
    with pytest.raises(Exception, match="picamera2 is not installed"):
        source.open()
