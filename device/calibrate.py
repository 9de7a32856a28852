"""`vitamin-device calibrate-latency`: each camera's constant offset relative to the sync
camera's, from a marker sequence the Pi draws itself (docs/contract.md, "Latency
calibration").

The Pi shows sync markers (`shared.sync_markers`) with random dwells, records when each
was drawn on its own clock, and films the screen with each camera in turn; `latency_fit`
turns each camera's frames into its offset. The offsets are stored relative to the sync
camera's, measured in the same run: the screen's own lag (scan-out, the panel) is the same
for every camera and cancels, and the pipeline needs no more, since the GoPro is aligned
through the sync camera. The config file is edited in place (the `latency_ns` line of each
`[[cameras]]` table), checked by parsing it back, and replaced atomically.
"""

from __future__ import annotations

import fcntl
import os
import re
import struct
import threading
import time
import tomllib
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from device.config import CameraConfig, ConfigError, parse_config
from device.latency_fit import Observations, OffsetFit, fit_offset
from device.session import stream_info
from device.sources.base import Frame, Source, SourceError
from shared.clock import SessionClock
from shared.manifest import write_atomic
from shared.sync_markers import SYNC_DICTIONARY, SYNC_ID_MAX, MarkerSchedule, render_screen

REFERENCE = "sync"  # offsets are stored relative to this camera's
DWELL_MS = (200.0, 300.0)  # long enough for >= 3 pure frames of each marker at 15 fps
LEAD_S = 1.0  # the screen starts this long after the camera is opened
DETECT_WIDTH = 320  # markers are detected at about this width
BLEND_WIDTH = 160  # and blends measured at this one (area averaging keeps them linear)


@dataclass(frozen=True)
class Shown:
    """What the screen showed: `ids[i]` from `change_ns[i]` (session clock) to `end_ns`."""

    change_ns: np.ndarray
    ids: np.ndarray
    end_ns: int
    sweep_ns: float = 0.0  # how long a change takes to cross the marker (the scan-out)


@dataclass(frozen=True)
class CameraResult:
    name: str
    fit: OffsetFit
    frames: int
    latency_ns: int = 0  # what is written: relative to the reference camera


def schedule_for(camera_index: int, seconds: float) -> MarkerSchedule:
    return MarkerSchedule.generate(seconds, seed=1000 + camera_index, dwell_ms=DWELL_MS)


# --- displays ----------------------------------------------------------------------------


class VirtualScreen:
    """The screen of synthetic cameras: it shows the schedule exactly when planned."""

    def play(self, schedule: MarkerSchedule, start_ns: int, clock: SessionClock) -> Shown:
        return Shown(
            np.asarray(schedule.change_ns, np.int64) + start_ns,
            np.asarray(schedule.ids),
            start_ns + schedule.end_ns,
        )


FBIO_WAITFORVSYNC = 0x40044620  # _IOW('F', 0x20, __u32), linux/fb.h
FBIOGET_VSCREENINFO = 0x4600  # struct fb_var_screeninfo (160 bytes): xres, yres, ...


class FramebufferScreen:
    """A screen on the Pi's HDMI output through the kernel's framebuffer (`/dev/fb0`).

    Each marker is written right after a vertical blank (`FBIO_WAITFORVSYNC`), top row
    first, so the new image is whole from that refresh on; its draw time is when the wait
    returned, on CLOCK_MONOTONIC. The constant from there to the light leaving the panel
    where the marker is (scan-out to its rows, the panel's response) is the same for every
    camera and cancels in the offsets relative to the sync camera; the scan-out to the
    marker's middle row is added to the draw times anyway (from the refresh period the
    waits measure), and its sweep over the marker's rows goes to the fit. The marker is
    kept to `height_fraction` of the screen's height so that the sweep stays short (about
    5 ms at 60 Hz). Needs the console (no desktop holding the display) and write access
    to the framebuffer (group `video`).
    """

    def __init__(
        self,
        path: Path = Path("/dev/fb0"),
        height_fraction: float = 0.4,
        sysfs: Path = Path("/sys/class/graphics"),
    ) -> None:
        sysfs = sysfs / path.name
        try:
            width, height = (int(v) for v in (sysfs / "virtual_size").read_text().split(","))
            self.bpp = int((sysfs / "bits_per_pixel").read_text())
            self.stride = int((sysfs / "stride").read_text())
            if self.bpp not in (16, 32):
                raise ValueError(f"{self.bpp} bits per pixel; needs 16 or 32")
            self._mem = np.memmap(path, np.uint8, "r+", shape=(height, self.stride))
            self._fd = os.open(path, os.O_RDWR)
        except (OSError, ValueError) as exc:
            raise SourceError(f"{path}: cannot use the framebuffer ({exc})") from None
        self.width = width  # the whole (virtual) buffer, cleared white
        try:  # the visible part of it
            info = fcntl.ioctl(self._fd, FBIOGET_VSCREENINFO, bytes(160))
            xres, yres, _, _, xoff, yoff = struct.unpack_from("6I", info)
        except OSError:  # not a framebuffer device (a file in its place): all of it
            xres, yres, xoff, yoff = width, height, 0, 0
        self.height = yres  # visible rows: the scan-out's
        module = max(1, int(yres * height_fraction) // 8)
        self.box = (8 * module, 13 * module)  # the screen layout's size, rows x columns
        self.module = module
        self._top = (yres - self.box[0]) // 2  # the box's first row on the screen
        self._y0 = yoff + self._top
        self._x0 = xoff + (xres - self.box[1]) // 2

    def _pixels(self, gray: np.ndarray) -> np.ndarray:
        g = gray.astype(np.uint32)
        if self.bpp == 16:
            px = ((g >> 3) << 11) | ((g >> 2) << 5) | (g >> 3)
            return px.astype("<u2").view(np.uint8).reshape(gray.shape[0], -1)
        return (g * 0x010101).astype("<u4").view(np.uint8).reshape(gray.shape[0], -1)

    def show(self, px: np.ndarray) -> None:
        """Write `rendered` pixels into the marker's box, top row first."""
        bytes_pp = self.bpp // 8
        x0 = self._x0 * bytes_pp
        self._mem[self._y0 : self._y0 + px.shape[0], x0 : x0 + px.shape[1]] = px

    def rendered(self, marker: int) -> np.ndarray:
        """The marker's layout in the framebuffer's pixel format, ready to write."""
        return self._pixels(render_screen(marker, False, self.module, field=False))

    def clear(self) -> None:
        self._mem[:, : self.width * self.bpp // 8] = 255  # white all over

    def _vsync(self) -> int:
        fcntl.ioctl(self._fd, FBIO_WAITFORVSYNC, b"\0\0\0\0")
        return time.clock_gettime_ns(time.CLOCK_MONOTONIC)

    def play(self, schedule: MarkerSchedule, start_ns: int, clock: SessionClock) -> Shown:
        self.clear()
        try:
            blanks = [self._vsync() for _ in range(13)]
        except OSError as exc:
            raise SourceError(
                f"framebuffer: no vertical-blank wait ({exc}); a desktop holding the display "
                "refuses it: run from the text console"
            ) from None
        period = float(np.median(np.diff(blanks)))
        rows = (self._top + self.module, self._top + 7 * self.module)  # the marker's black square
        to_middle = round(period * (rows[0] + rows[1]) / 2 / self.height)
        drawn = []
        for c, marker in zip(schedule.change_ns, schedule.ids, strict=True):
            px = self.rendered(marker)
            due = start_ns + c - clock.realtime_minus_monotonic_ns
            while (wait := due - time.clock_gettime_ns(time.CLOCK_MONOTONIC)) > 4_000_000:
                time.sleep((wait - 3_000_000) / 1e9)
            t = self._vsync()
            self.show(px)
            drawn.append(clock.from_monotonic_ns(t) + to_middle)
        due = start_ns + schedule.end_ns - clock.realtime_minus_monotonic_ns
        time.sleep(max(0.0, (due - time.clock_gettime_ns(time.CLOCK_MONOTONIC)) / 1e9))
        self.clear()
        self._mem.flush()
        sweep = period * (rows[1] - rows[0]) / self.height
        return Shown(np.asarray(drawn, np.int64), np.asarray(schedule.ids), drawn[-1] + 1, sweep)


# --- filming -----------------------------------------------------------------------------


def open_source(
    camera: CameraConfig, clock: SessionClock, screen_at: tuple, synthetic: dict | None = None
) -> Source:
    """The camera's source; a synthetic one films the calibration screen (pattern `sync`)
    or sees none (`moving`), its timestamps lagging by `synthetic_latency_ns`
    (`synthetic`: more `SyntheticOptions`, e.g. a benchmark's timestamp jitter)."""
    if camera.source == "synthetic":
        from device.sources.synthetic import SyntheticOptions, SyntheticSource
        from shared.sync_markers import SyncScreen

        start_ns, schedule = screen_at
        options = {"seed": zlib.crc32(camera.name.encode()) & 0xFFFF, "noise": 1.0}
        return SyntheticSource(
            camera.name,
            camera.width,
            camera.height,
            camera.fps,
            clock,
            SyntheticOptions(
                pattern="sync",
                screen=SyncScreen(((start_ns, schedule),)) if camera.pattern == "sync" else None,
                exposure_us=camera.exposure_us,
                latency_ns=camera.synthetic_latency_ns,
                realtime=False,  # frames as fast as they render, times one period apart
                **(options | (synthetic or {})),
            ),
        )
    from device.sources import make_source

    return make_source(camera, clock)


def film(
    camera: CameraConfig,
    screen: VirtualScreen | FramebufferScreen,
    schedule: MarkerSchedule,
    clock: SessionClock,
    synthetic: dict | None = None,
) -> tuple[list[Frame], Shown]:
    """Open the camera, play the schedule on the screen, keep the frames while it runs."""
    start_ns = clock.now_ns() + int(LEAD_S * 1e9)
    source = open_source(camera, clock, (start_ns, schedule), synthetic)
    if camera.phase_fps is not None:  # the sync camera's rate in the sync phases (29.5 fps),
        source.set_frame_rate(camera.phase_fps)  # which sweeps a 60 Hz screen's refreshes
    result: dict[str, Shown | BaseException] = {}

    def play() -> None:
        try:
            result["shown"] = screen.play(schedule, start_ns, clock)
        except BaseException as exc:  # noqa: BLE001 (handed to the filming thread)
            result["error"] = exc

    frames: list[Frame] = []
    source.open()
    try:
        player = threading.Thread(target=play, name="calibration-screen", daemon=True)
        player.start()
        end_ns = start_ns + schedule.end_ns + 200_000_000
        for frame in source.frames():
            if frame.t_ns > end_ns:
                break
            if frame.t_ns >= start_ns - 100_000_000:
                frames.append(frame)
        player.join()
    finally:
        source.close()
    if "error" in result:
        raise result["error"]  # type: ignore[misc]
    return frames, result["shown"]  # type: ignore[return-value]


def observations(camera: CameraConfig, frames: list[Frame]) -> Observations:
    """Decode, detect the sync markers, and put each frame's timing model beside it."""
    import cv2
    import simplejpeg

    info = stream_info(camera).model_copy(update={"latency_ns": 0})
    detector = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, SYNC_DICTIONARY)),
        cv2.aruco.DetectorParameters(),
    )
    images, ids = [], []
    for frame in frames:
        gray = simplejpeg.decode_jpeg(frame.jpeg, colorspace="GRAY")[..., 0]
        _, found, _ = detector.detectMarkers(_scaled(gray, DETECT_WIDTH))
        valid = [int(i) for i in (found.ravel() if found is not None else ()) if i <= SYNC_ID_MAX]
        ids.append(valid[0] if len(valid) == 1 else -1)
        images.append(_scaled(gray, BLEND_WIDTH))
    exposure = [f.exposure_us or camera.exposure_us or 0 for f in frames]
    return Observations(
        times_ns=np.asarray([f.t_ns for f in frames], np.int64),
        mid_offset_ns=np.asarray([info.mid_exposure_offset_ns(e or None) for e in exposure]),
        exposure_ns=np.asarray(exposure, np.float64) * 1000,
        ids=np.asarray(ids, np.int64),
        images=np.stack(images) if images else np.zeros((0, 1, 1), np.uint8),
    )


def _scaled(gray: np.ndarray, width: int) -> np.ndarray:
    import cv2

    if gray.shape[1] <= 1.25 * width:
        return gray
    size = (width, round(gray.shape[0] * width / gray.shape[1]))
    return cv2.resize(gray, size, interpolation=cv2.INTER_AREA)


def calibrate_camera(
    camera: CameraConfig,
    index: int,
    screen: VirtualScreen | FramebufferScreen,
    seconds: float,
    clock: SessionClock,
    synthetic: dict | None = None,
) -> CameraResult:
    """Film the `index`-th camera's schedule and fit its offset (raises `CalibrationError`,
    `SourceError`)."""
    schedule = schedule_for(index, seconds)
    frames, shown = film(camera, screen, schedule, clock, synthetic)
    sweep = shown.sweep_ns + (camera.readout_us or 0) * 1000  # the screen's and the sensor's
    obs = observations(camera, frames)
    fit = fit_offset(obs, shown.change_ns, shown.ids, camera.name, sweep_ns=sweep)
    return CameraResult(camera.name, fit, len(frames))


def relative_latencies(results: list[CameraResult], cameras: list[CameraConfig]) -> list:
    """Each result with `latency_ns` relative to the reference camera's (whose configured
    value is kept: it is the sync camera's own, which the screen cannot measure)."""
    by_name = {r.name: r for r in results}
    ref = by_name[REFERENCE]
    ref_config = next(c for c in cameras if c.name == REFERENCE)
    out = []
    for r in results:
        if r.name == REFERENCE:
            value = ref_config.latency_ns
        else:
            value = round(r.fit.offset_ns - ref.fit.offset_ns) + ref_config.latency_ns
        out.append(CameraResult(r.name, r.fit, r.frames, value))
    return out


# --- the config file ---------------------------------------------------------------------

_TABLE = re.compile(r"^\s*\[")
_CAMERAS = re.compile(r"^\s*\[\[\s*cameras\s*\]\]\s*(#.*)?$")
_NAME = re.compile(r"""^\s*name\s*=\s*(?:"([^"]*)"|'([^']*)')\s*(#.*)?$""")
_LATENCY = re.compile(r"^\s*latency_ns\s*=")


def set_latencies(path: Path, latencies: dict[str, int], note: str = "") -> None:
    """Set each named camera's `latency_ns` in the TOML file, the rest of it as it was
    (comments, order); atomic; raises `ConfigError` when the file cannot be edited so."""
    text = path.read_text()
    old = tomllib.loads(text)
    lines = text.splitlines(keepends=True)
    blocks: list[list[int]] = []  # line numbers of each [[cameras]] table, header first
    current: list[int] | None = None
    for i, line in enumerate(lines):
        if _CAMERAS.match(line):
            current = [i]
            blocks.append(current)
        elif _TABLE.match(line):
            current = None  # another table ends the camera's
        elif current is not None:
            current.append(i)
    edits: dict[int, str] = {}  # line -> replacement (the name's line gets one appended)
    done = set()
    for block in blocks:
        names = [m.group(1) or m.group(2) for i in block if (m := _NAME.match(lines[i]))]
        if len(names) != 1 or names[0] not in latencies:
            continue
        name = names[0]
        value = f"latency_ns = {latencies[name]}{f'  # {note}' if note else ''}\n"
        existing = [i for i in block if _LATENCY.match(lines[i])]
        if existing:
            edits[existing[0]] = value
        else:
            at = next(i for i in block if _NAME.match(lines[i]))
            line = lines[at] if lines[at].endswith("\n") else lines[at] + "\n"
            edits[at] = line + value
        done.add(name)
    missing = sorted(set(latencies) - done)
    if missing:
        raise ConfigError(
            f"{path}: no [[cameras]] table with name = {missing[0]!r} to write latency_ns in"
        )
    new_text = "".join(edits.get(i, line) for i, line in enumerate(lines))
    expected = {**old, "cameras": [dict(c) for c in old.get("cameras", [])]}
    for camera in expected["cameras"]:
        if camera.get("name") in latencies:
            camera["latency_ns"] = latencies[camera["name"]]
    if tomllib.loads(new_text) != expected:
        raise ConfigError(f"{path}: could not edit latency_ns in place; set it by hand")
    parse_config(expected, str(path))
    write_atomic(path, new_text.encode(), mode=path.stat().st_mode & 0o7777)
