"""CSI cameras through picamera2 (only on a Raspberry Pi; the import is optional).

Each request's `SensorTimestamp` (libcamera: ns on CLOCK_BOOTTIME; on a Pi the CSI
receiver's frame start, i.e. the end of the first row's exposure: docs/contract.md, "Frame
timestamps") is moved to CLOCK_MONOTONIC and then to the session clock; `ExposureTime`
(us) travels with the frame. `set_frame_rate` sets `FrameDurationLimits` while streaming
(the recorder detunes the sync camera outside episodes). libcamera gives no driver
sequence number, so the sequence is counted in frame periods from the timestamps: a frame
the pipeline dropped still shows as a gap. Raw
RGB is encoded once with simplejpeg (the Pi 5 has no hardware JPEG encoder).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import numpy as np
import simplejpeg

from device.sources.base import Frame, Source, SourceError, SourceGone, boottime_minus_monotonic_ns
from shared.clock import SessionClock


def load_picamera2() -> type:
    try:
        from picamera2 import Picamera2
    except ImportError as exc:
        raise SourceError(
            "picamera2 is not installed (on a Pi: `sudo apt install python3-picamera2`, and a "
            "venv made with --system-site-packages, which `make device-install` does)"
        ) from exc
    return Picamera2


class Picamera2Source(Source):
    def __init__(
        self,
        name: str,
        camera_num: int,
        width: int,
        height: int,
        fps: float,
        clock: SessionClock,
        *,
        exposure_us: int | None = None,
        quality: int = 85,
        picamera2_class: type | None = None,
    ) -> None:
        self.name = name
        self.camera_num = camera_num
        self.width, self.height, self.fps = width, height, fps
        self.clock = clock
        self.exposure_us = exposure_us
        self.quality = quality
        self._cls = picamera2_class
        self._cam: Any = None
        self._boot_offset_ns = 0
        self._rate = fps  # the frame rate now (set_frame_rate), fps nominally

    def _frame_duration(self) -> dict:
        frame_us = int(round(1e6 / self._rate))
        return {"FrameDurationLimits": (frame_us, frame_us)}

    def set_frame_rate(self, fps: float) -> bool:
        """libcamera applies FrameDurationLimits a few frames after `set_controls`."""
        self._rate = fps
        cam = self._cam
        if cam is not None:
            cam.set_controls(self._frame_duration())
        return True

    def _controls(self) -> dict:
        controls: dict = self._frame_duration()
        if self.exposure_us is not None:
            controls.update(AeEnable=False, ExposureTime=self.exposure_us)
        return controls

    def open(self) -> None:
        cls = self._cls or load_picamera2()
        try:
            cam = cls(self.camera_num)
            config = cam.create_video_configuration(
                main={"size": (self.width, self.height), "format": "RGB888"},
                buffer_count=6,
                controls=self._controls(),
            )
            cam.configure(config)
            cam.start()
        except (RuntimeError, OSError, IndexError) as exc:
            raise SourceGone(f"{self.name}: camera {self.camera_num} unavailable: {exc}") from exc
        self._cam = cam
        self._boot_offset_ns = boottime_minus_monotonic_ns()

    def frames(self) -> Iterator[Frame]:
        if self._cam is None:
            raise SourceError(f"{self.name}: frames() before open()")
        seq, last_ts = -1, None
        while self._cam is not None:
            try:
                request = self._cam.capture_request()
            except (RuntimeError, OSError) as exc:
                raise SourceGone(f"{self.name}: capture failed: {exc}") from exc
            try:
                metadata = request.get_metadata()
                pixels = request.make_array("main")
            finally:
                request.release()
            ts = int(metadata["SensorTimestamp"])
            period_ns = 1e9 / self._rate
            seq += 1 if last_ts is None else max(1, round((ts - last_ts) / period_ns))
            last_ts = ts
            yield Frame(
                self._encode(pixels),
                self.clock.from_monotonic_ns(ts - self._boot_offset_ns),
                seq,
                _int_or_none(metadata.get("ExposureTime")),
            )

    def _encode(self, pixels: np.ndarray) -> bytes:
        # picamera2's "RGB888" is B, G, R in memory (OpenCV order).
        return simplejpeg.encode_jpeg(
            np.ascontiguousarray(pixels[:, :, :3]), quality=self.quality, colorspace="BGR"
        )

    def close(self) -> None:
        cam, self._cam = self._cam, None
        if cam is None:
            return
        for step in (cam.stop, cam.close):
            with contextlib.suppress(RuntimeError, OSError):  # a camera that already failed
                step()


def _int_or_none(value: object) -> int | None:
    return int(value) if isinstance(value, int | float) and value > 0 else None
