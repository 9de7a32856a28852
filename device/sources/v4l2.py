"""USB UVC cameras through V4L2 (linuxpy): MJPEG passed through untouched.

Timestamps are the kernel buffer timestamps (CLOCK_MONOTONIC for uvcvideo) and the
sequence numbers the driver's, so a frame the driver dropped shows as a gap. Cameras
are addressed by stable paths (`/dev/v4l/by-path/...`), which resolve to `/dev/videoN`.
"""

from __future__ import annotations

import contextlib
import errno
from collections.abc import Iterator
from pathlib import Path

from device.sources.base import Frame, Source, SourceError, SourceGone
from shared.clock import SessionClock

# Errors that mean the device went away (unplugged, USB reset).
GONE_ERRNOS = {errno.ENODEV, errno.ENXIO, errno.EIO, errno.ENOENT, errno.ESHUTDOWN, errno.EPIPE}
MANUAL_EXPOSURE = 1  # V4L2_EXPOSURE_MANUAL
UVC_EXPOSURE_UNIT_US = 100  # exposure_time_absolute counts 100 us
STALL_S = 2.0  # no frame for this long: treat the camera as gone and reopen it


def buffer_time_ns(secs: int, usecs: int) -> int:
    """A `struct timeval` buffer timestamp as integer nanoseconds (no float rounding)."""
    return secs * 1_000_000_000 + usecs * 1000


class V4L2Source(Source):
    def __init__(
        self,
        name: str,
        device: str,
        width: int,
        height: int,
        fps: float,
        clock: SessionClock,
        *,
        exposure_us: int | None = None,
        buffers: int = 8,  # 267 ms of slack at 30 fps before the driver drops frames
        device_class: type | None = None,  # linuxpy's Device and VideoCapture unless given
        capture_class: type | None = None,
    ) -> None:
        self.name = name
        self.device_path = device
        self.width, self.height, self.fps = width, height, fps
        self.clock = clock
        self.requested_exposure_us = exposure_us
        self.exposure_us: int | None = None
        self.buffers = buffers
        self._device_class = device_class
        self._capture_class = capture_class
        self._device = None

    def open(self) -> None:
        from linuxpy.video.device import BufferType, Device, PixelFormat

        if not Path(self.device_path).exists():
            raise SourceGone(f"{self.name}: {self.device_path} is not present")
        try:
            device = (self._device_class or Device)(str(Path(self.device_path).resolve()))
            device.open()
            device.set_format(BufferType.VIDEO_CAPTURE, self.width, self.height, "MJPG")
            fmt = device.get_format(BufferType.VIDEO_CAPTURE)
            if fmt.pixel_format != PixelFormat.MJPEG or (fmt.width, fmt.height) != (
                self.width,
                self.height,
            ):
                device.close()
                raise SourceError(
                    f"{self.name}: {self.device_path} gives {fmt.width}x{fmt.height} "
                    f"{PixelFormat(fmt.pixel_format).name}, not {self.width}x{self.height} MJPEG"
                )
            device.set_fps(BufferType.VIDEO_CAPTURE, self.fps)
            self._device = device
            self.exposure_us = self._exposure(device)
        except OSError as exc:
            raise _gone_or_error(self.name, exc) from exc

    def _exposure(self, device) -> int | None:
        """Apply a fixed exposure if configured; report it only when it is fixed and known."""
        controls = device.controls
        try:
            if self.requested_exposure_us is not None:
                controls["auto_exposure"].value = MANUAL_EXPOSURE
                units = max(1, round(self.requested_exposure_us / UVC_EXPOSURE_UNIT_US))
                controls["exposure_time_absolute"].value = units
            if controls["auto_exposure"].value != MANUAL_EXPOSURE:
                return None
            return int(controls["exposure_time_absolute"].value) * UVC_EXPOSURE_UNIT_US
        except (KeyError, OSError):
            return None

    def frames(self) -> Iterator[Frame]:
        from linuxpy.video.device import VideoCapture

        if self._device is None:
            raise SourceError(f"{self.name}: frames() before open()")
        stall_s = max(STALL_S, 10 / self.fps)
        try:
            capture_class = self._capture_class or VideoCapture
            with capture_class(self._device, size=self.buffers) as capture:
                reader = capture.buffer.frame_reader
                while True:
                    frame = reader.read(timeout=stall_s)
                    if frame is None:  # a camera that hangs without an error
                        raise SourceGone(f"{self.name}: no frame for {stall_s:.0f} s")
                    ts = frame.buff.timestamp
                    t_ns = self.clock.from_monotonic_ns(buffer_time_ns(ts.secs, ts.usecs))
                    yield Frame(bytes(frame.data), t_ns, frame.buff.sequence, self.exposure_us)
        except OSError as exc:
            raise _gone_or_error(self.name, exc) from exc

    def close(self) -> None:
        device, self._device = self._device, None
        if device is not None:
            with contextlib.suppress(OSError):  # already gone
                device.close()


def _gone_or_error(name: str, exc: OSError) -> SourceError:
    if exc.errno in GONE_ERRNOS:
        return SourceGone(f"{name}: camera gone ({exc.strerror or exc})")
    return SourceError(f"{name}: V4L2 error: {exc}")
