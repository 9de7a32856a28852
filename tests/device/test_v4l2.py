"""The V4L2 adapter against a recorded sequence of linuxpy calls (no camera in CI).

The fakes stand in for linuxpy's `Device` and `VideoCapture` only; the frames they
replay carry kernel-style buffer timestamps (CLOCK_MONOTONIC timeval) and sequences.
"""

from __future__ import annotations

import errno
import time
from types import SimpleNamespace

import pytest
from linuxpy.video.device import PixelFormat

from device.sources.base import SourceError, SourceGone
from device.sources.v4l2 import V4L2Source
from shared.clock import SessionClock


class Control:
    def __init__(self, value: int) -> None:
        self.value = value


class FakeDevice:
    opened: list[FakeDevice] = []
    pixel_format = PixelFormat.MJPEG

    def __init__(self, node: str) -> None:
        self.node, self.calls = node, [f"Device({node})"]
        self.controls = {"auto_exposure": Control(3), "exposure_time_absolute": Control(156)}
        FakeDevice.opened.append(self)

    def open(self) -> None:
        self.calls.append("open")

    def set_format(self, buffer_type, width, height, fourcc) -> None:
        self.calls.append(f"set_format({width}x{height} {fourcc})")
        self.size = (width, height)

    def get_format(self, buffer_type):
        return SimpleNamespace(
            width=self.size[0], height=self.size[1], pixel_format=self.pixel_format
        )

    def set_fps(self, buffer_type, fps) -> None:
        self.calls.append(f"set_fps({fps})")

    def close(self) -> None:
        self.calls.append("close")


def _buffer(mono_ns: int, sequence: int, data: bytes):
    timestamp = SimpleNamespace(
        secs=mono_ns // 1_000_000_000, usecs=mono_ns % 1_000_000_000 // 1000
    )
    return SimpleNamespace(data=data, buff=SimpleNamespace(timestamp=timestamp, sequence=sequence))


class FakeCapture:
    """Replays `script`: frames, then None (a stall) or an OSError (unplugged)."""

    script: list = []

    def __init__(self, device: FakeDevice, size: int) -> None:
        device.calls.append(f"VideoCapture(size={size})")
        items = iter(self.script)

        def read(timeout=None):
            item = next(items)
            if isinstance(item, BaseException):
                raise item
            return item

        self.buffer = SimpleNamespace(frame_reader=SimpleNamespace(read=read))

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


@pytest.fixture
def stable_path(tmp_path):
    node = tmp_path / "video2"
    node.touch()
    link = tmp_path / "platform-xhci-hcd.0-usb-0:1:1.0-video-index0"
    link.symlink_to(node)
    return link, node


def _source(link, clock, **kwargs):
    return V4L2Source(
        "tactile_left",
        str(link),
        640,
        480,
        30,
        clock,
        device_class=FakeDevice,
        capture_class=FakeCapture,
        **kwargs,
    )


def test_mjpeg_passes_through_with_kernel_time_and_sequence(stable_path):
    link, node = stable_path
    clock = SessionClock.start()
    now = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
    jpegs = [b"\xff\xd8frame%d\xff\xd9" % i for i in range(4)]
    FakeCapture.script = [
        _buffer(now + 0, 100, jpegs[0]),
        _buffer(now + 33_333_000, 101, jpegs[1]),
        _buffer(now + 99_999_000, 103, jpegs[2]),  # the driver lost sequence 102
        OSError(errno.ENODEV, "No such device"),  # unplugged
    ]
    FakeDevice.opened = []
    source = _source(link, clock, exposure_us=2000)
    source.open()
    frames = []
    with pytest.raises(SourceGone, match="camera gone"):
        for frame in source.frames():
            frames.append(frame)
    source.close()
    device = FakeDevice.opened[0]
    assert device.node == str(node)  # opened through the stable path's target
    assert device.calls == [
        "Device(" + str(node) + ")",
        "open",
        "set_format(640x480 MJPG)",
        "set_fps(30)",
        "VideoCapture(size=8)",
        "close",
    ]
    assert [f.jpeg for f in frames] == jpegs[:3]  # bytes untouched
    assert [f.seq for f in frames] == [100, 101, 103]
    assert [f.t_ns for f in frames] == [
        clock.from_monotonic_ns(now // 1000 * 1000 + d) for d in (0, 33_333_000, 99_999_000)
    ]
    # a fixed exposure is applied in the UVC unit of 100 us and reported with each frame
    assert device.controls["auto_exposure"].value == 1
    assert device.controls["exposure_time_absolute"].value == 20
    assert {f.exposure_us for f in frames} == {2000}


def test_stall_is_gone_and_wrong_format_is_an_error(stable_path):
    link, _ = stable_path
    clock = SessionClock.start()
    FakeCapture.script = [None]  # select() timed out: no frame at all
    source = _source(link, clock)
    source.open()
    with pytest.raises(SourceGone, match="no frame"):
        next(source.frames())
    assert source.exposure_us is None  # auto exposure: not fixed, not reported
    FakeDevice.pixel_format = PixelFormat.YUYV
    try:
        with pytest.raises(SourceError, match="not 640x480 MJPEG"):
            _source(link, clock).open()
    finally:
        FakeDevice.pixel_format = PixelFormat.MJPEG
