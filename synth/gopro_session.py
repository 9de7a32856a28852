"""Synthetic sessions with a known clock mapping, for tests, benchmarks and the demo.

The sync screen (a `SyncScreen`) is rendered as each camera would film it: the screen in
perspective in front of a dark background, blurred, with sensor noise, and every frame
integrated over its exposure, so a frame taken mid-change is a blend of two markers. The
sync camera runs on the session clock with timestamp jitter and dropped frames; the GoPro
runs on its own clock: session_ns = offset_ns + (1 + drift_ppm 1e-6) * gopro_s * 1e9.

The result is a real session folder (`raw/session.json`, `raw/segment_0000.mcap`,
`raw/gopro/GX01nnnn.MP4`, more chapters when asked) that the pipeline reads like any other.
With `dense_only_in_phases` only the sync phases are rendered (the clip then has a gap in
its timestamps and the MCAP only sync-camera frames), so 30-minute sessions stay cheap.
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from fractions import Fraction
from functools import lru_cache
from pathlib import Path

import av
import cv2
import numpy as np
import simplejpeg
import yaml

from server.pipeline.gripper import (
    ARUCO_CONFIG,
    CALIBRATION_CLIP,
    INTRINSICS,
    Fisheye,
    fisheye_for,
)
from server.pipeline.video import SHUTTER_TAG
from shared.manifest import (
    ClockInfo,
    Episode,
    SegmentInfo,
    SessionManifest,
    StreamInfo,
    segment_name,
    session_id_for,
    write_manifest,
)
from shared.mcapio import SegmentWriter, file_sha256
from shared.sync_markers import (
    FINGER_DICTIONARY,
    SCREEN_MODULES,
    MarkerSchedule,
    ShowsState,
    SyncScreen,
    render_marker,
    render_screen,
)
from shared.topics import STREAM_TOPICS, SYNC_IMAGE

SESSION_EPOCH_NS = 1_765_620_000_000_000_000  # 2025-12-13, so timestamps read like dates
MODULE_PX = 30  # one marker module in screen pixels before warping
SCREEN_WHITE, SCREEN_BLACK, ROOM = 0.9, 0.02, 0.04  # linear light
GAMMA = 2.2  # the cameras' response: code = 255 * light ** (1 / GAMMA)
SCREEN_FILL = (0.55, 0.7)  # the screen's height in a camera's image, drawn per view


Scene = Callable[[int], np.ndarray]  # session ns -> grey frame, for the GoPro between phases


def video_rate(fps: float) -> Fraction:
    """59.94 -> 60000/1001, 29.97 -> 30000/1001, 60 -> 60."""
    ntsc = round(fps * 1.001)
    if abs(fps - ntsc / 1.001) < 1e-3 and abs(fps - round(fps)) > 1e-3:
        return Fraction(ntsc * 1000, 1001)
    return Fraction(fps).limit_denominator(1000)


class ScreenView:
    """The sync screen as one camera films it, integrated over an exposure.

    Rendered in linear light (the screen's white 0.9, its black 0.02, the room 0.04),
    integrated over the exposure (the timing field's pulse included), then through the
    camera's response (gamma 1/2.2, as an ISP's JPEG or a GoPro's H.264 is) with noise.
    """

    def __init__(
        self,
        screen: ShowsState,
        size: tuple[int, int],
        seed: int,
        blur: float = 0.8,
        noise: float = 3.0,
        field: bool = True,
        scanout_ns: int = 0,
        fill: tuple[float, float] = SCREEN_FILL,
    ) -> None:
        self.screen = screen
        self.size = size
        self.blur = blur
        self.field = field
        rng = np.random.default_rng(seed)
        self.homography = _pose(rng, size, fill)
        # an LCD updates its rows top to bottom: the pixel showing screen height y (0 at the
        # top, 1 at the bottom) shows a change scanout_ns * y after it was drawn (without a
        # scan-out, one column of zeros, so that frames stay row by row)
        self.scan_delay = (
            scanout_ns * _screen_heights(self.homography, size)
            if scanout_ns
            else np.zeros((size[1], 1))
        )
        self.noise = rng.normal(0, noise, (4, size[1], size[0])).astype(np.float32)
        self.rng = rng
        self._base = lru_cache(maxsize=8)(self._render_base)

    def _render_base(self, state: tuple[int | None, bool]) -> np.ndarray:
        marker, pulse = state
        canvas = render_screen(marker, pulse, MODULE_PX, self.field)
        linear = SCREEN_BLACK + (SCREEN_WHITE - SCREEN_BLACK) * canvas.astype(np.float32) / 255
        warped = cv2.warpPerspective(
            linear, self.homography, self.size, flags=cv2.INTER_AREA, borderValue=ROOM
        )
        return cv2.GaussianBlur(warped, (0, 0), self.blur) if self.blur > 0 else warped

    def frame(self, t0_ns: int, t1_ns: int, readout_ns: int = 0) -> np.ndarray:
        """Grey image of an exposure over [t0, t1) session time.

        With `readout_ns` (a rolling shutter), image row r is exposed over
        [t0, t1) + readout_ns r / height: each row integrates the screen over its own window
        (0: a global shutter, every row over [t0, t1)).
        """
        h = self.size[1]
        # each pixel's window, in the time of what the screen was drawn: its row's delay
        # less the screen's scan-out delay where it looks
        shift = readout_ns * np.arange(h)[:, None] / h - self.scan_delay
        early = t0_ns - int(self.scan_delay.max())
        bounds = [early, *self.screen.state_changes_between(early + 1, t1_ns + readout_ns)]
        bounds.append(t1_ns + readout_ns)
        exposure = max(1, t1_ns - t0_ns)
        img = np.zeros(self.size[::-1], np.float32)
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            # overlap of [a, b) with each pixel's window [t0 + shift, t1 + shift)
            w = np.clip(np.minimum(b, t1_ns + shift) - np.maximum(a, t0_ns + shift), 0, None)
            if np.any(w > 0):
                w = (w / exposure).astype(np.float32)
                img += w * self._base(self.screen.state_at(a))
        code = 255 * np.power(np.clip(img, 0, 1), 1 / GAMMA)
        code += self.noise[int(self.rng.integers(len(self.noise)))]
        return np.clip(code + 0.5, 0, 255).astype(np.uint8)


def _screen_heights(homography: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Per image pixel, the height on the screen canvas it looks at (0 top, 1 bottom)."""
    w, h = size
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    pts = cv2.perspectiveTransform(
        np.stack([xs, ys], -1).reshape(1, -1, 2), np.linalg.inv(homography)
    )
    y = pts[0, :, 1].reshape(h, w) / (SCREEN_MODULES[1] * MODULE_PX)
    return np.clip(y, 0, 1).astype(np.float64)


def _pose(rng: np.random.Generator, size: tuple[int, int], fill: tuple[float, float]) -> np.ndarray:
    """A homography putting the screen canvas in view, turned and tilted a little, its
    height a fraction of the image's drawn from `fill`."""
    w, h = size
    sw, sh = SCREEN_MODULES[0] * MODULE_PX, SCREEN_MODULES[1] * MODULE_PX
    side = h * rng.uniform(*fill)
    angle = rng.uniform(-0.25, 0.25)
    centre = np.array([w / 2, h / 2]) + rng.uniform(-0.05, 0.05, 2) * [w, h]
    a = sw / sh / 2
    half = np.array([[-a, -0.5], [a, -0.5], [a, 0.5], [-a, 0.5]]) * side
    half = half + rng.uniform(-0.06, 0.06, (4, 2)) * side  # perspective
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    dst = (half @ rot.T + centre).astype(np.float32)
    src = np.array([[0, 0], [sw, 0], [sw, sh], [0, sh]], np.float32)
    return cv2.getPerspectiveTransform(src, dst)


# --- GoPro ---------------------------------------------------------------------------


@dataclass(frozen=True)
class GoproClock:
    """session_ns = offset_ns + scale * gopro_s * 1e9."""

    offset_ns: int
    drift_ppm: float

    @property
    def scale(self) -> float:
        return 1 + self.drift_ppm * 1e-6

    def session_ns(self, gopro_s: float) -> int:
        return self.offset_ns + round(self.scale * gopro_s * 1e9)


def _open_writer(path: Path, size: tuple[int, int], rate: Fraction, shutter_s: float | None):
    container = av.open(str(path), mode="w", format="mp4")
    tag = "" if shutter_s is None else f" {SHUTTER_TAG}{shutter_s:.9f}"
    container.metadata["comment"] = f"vitamin synthetic GoPro{tag}"
    stream = container.add_stream("libx264", rate=rate)
    cc = stream.codec_context  # (PyAV 19 deprecates these on the stream)
    cc.width, cc.height = size
    cc.pix_fmt = "yuv420p"
    cc.options = {"preset": "ultrafast", "tune": "zerolatency", "crf": "20"}
    return container, stream


def _encode(container, stream, gray: np.ndarray, index: int) -> None:
    """Encode frame `index` of the chapter (pts in frame periods, the codec's time base)."""
    frame = av.VideoFrame.from_ndarray(gray, format="gray").reformat(format="yuv420p")
    frame.pts = index
    frame.time_base = 1 / stream.codec_context.framerate
    container.mux(stream.encode(frame))


def write_gopro_chapters(
    frames: Iterator[tuple[int, np.ndarray]],
    out_dir: Path,
    size: tuple[int, int],
    fps: float,
    shutter_s: float | None,
    recording: int = 1,
    chapter_frames: int | None = None,
) -> list[Path]:
    """Encode (frame index, grey image) pairs as GoPro chapters GX01nnnn.MP4, GX02nnnn.MP4...

    `shutter_s` is written as a comment tag (None: no tag, the exposure is unknown)."""
    rate = video_rate(fps)
    paths: list[Path] = []
    container = stream = None
    chapter_start = 0
    for index, gray in frames:
        if container is None or (chapter_frames and index - chapter_start >= chapter_frames):
            if container is not None:
                container.mux(stream.encode(None))
                container.close()
                chapter_start += chapter_frames
            paths.append(Path(out_dir) / f"GX{len(paths) + 1:02d}{recording:04d}.MP4")
            container, stream = _open_writer(paths[-1], size, rate, shutter_s)
        _encode(container, stream, gray, index - chapter_start)
    if container is not None:
        container.mux(stream.encode(None))
        container.close()
    return paths


def gopro_frames(
    screen: SyncScreen,
    clock: GoproClock,
    n_frames: int,
    *,
    size: tuple[int, int],
    fps: float,
    exposure_s: float,
    seed: int,
    keep: list[tuple[int, int]] | None = None,
    scene: Scene | None = None,
    field: bool = True,
    readout_s: float = 0.0,
    scanout_s: float = 0.0,
    fill: tuple[float, float] = SCREEN_FILL,
) -> Iterator[tuple[int, np.ndarray]]:
    """(index, image) of GoPro frames whose session time is in one of `keep` (all if None),
    and the first frame always (a clip's time starts at its first frame, as a GoPro's does).

    Away from the sync phases (0.3 s margin) `scene`, if given, draws the frame instead.
    Without `field` the screen shows no timing field (the page before it had one).
    `readout_s`: the rolling shutter's readout, top row to bottom row (0: global shutter);
    a frame's time is its top row's start of exposure.
    """
    view = ScreenView(screen, size, seed, field=field, scanout_ns=round(scanout_s * 1e9), fill=fill)
    phases = _phase_spans(screen)
    rate = float(video_rate(fps))
    for i in range(n_frames):
        t0 = clock.session_ns(i / rate)
        if keep is not None and i and not any(a <= t0 < b for a, b in keep):
            continue
        if scene is not None and not any(a <= t0 < b for a, b in phases):
            yield i, scene(t0)
        else:
            e_ns, r_ns = (round(x * clock.scale * 1e9) for x in (exposure_s, readout_s))
            yield i, view.frame(t0, t0 + e_ns, r_ns)


def render_gopro_clip(
    screen: SyncScreen,
    out: Path,
    *,
    offset_ns: int,
    session_stop_ns: int,
    drift_ppm: float,
    size: tuple[int, int] = (960, 720),
    fps: float = 59.94,
    exposure_s: float = 1 / 240,
    seed: int = 0,
    scene: Scene | None = None,
) -> Path:
    """Write `out` (one chapter): what a GoPro filming `screen` records.

    The clip's time 0 is session time `offset_ns` (when the GoPro started) and its clock
    runs `drift_ppm` fast: session_ns = offset_ns + (1 + drift_ppm 1e-6) * clip_s * 1e9.
    It records until session time `session_stop_ns`. Away from the sync phases `scene`
    (session ns -> grey image of `size`) draws what the camera sees, e.g. `finger_scene`.
    """
    clock = GoproClock(offset_ns, drift_ppm)
    n = int((session_stop_ns - offset_ns) / clock.scale * 1e-9 * float(video_rate(fps)))
    if n < 1:
        raise ValueError("session_stop_ns must come after offset_ns")
    frames = gopro_frames(
        screen, clock, n, size=size, fps=fps, exposure_s=exposure_s, seed=seed, scene=scene
    )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    (path,) = write_gopro_chapters(frames, out.parent, size, fps, exposure_s, recording=9999)
    path.replace(out)
    return out


# --- a whole session -------------------------------------------------------------------


@dataclass(frozen=True)
class SessionSpec:
    seed: int = 0
    duration_s: float = 40.0
    phase_s: float = 10.0
    end_phase: bool = True
    drift_ppm: float = 50.0
    gopro_delay_s: float = 1.5  # GoPro time 0 is this long after the session started
    gopro_size: tuple[int, int] = (320, 240)
    gopro_fps: float = 59.94
    gopro_exposure_s: float = 1 / 240
    gopro_readout_s: float = 0.0  # rolling shutter, top to bottom row (0: global shutter)
    chapter_frames: int | None = None
    pi_size: tuple[int, int] = (320, 240)
    pi_fps: float = 30.0
    pi_exposure_us: int | None = 3000
    pi_jitter_s: float = 1e-4
    pi_drop_rate: float = 0.01
    tactile: bool = True
    dense_only_in_phases: bool = False
    dwell_ms: tuple[float, float] = (80.0, 160.0)
    display_hz: float | None = None  # changes drawn at this refresh rate (None: exactly on time)
    display_jitter_s: float = 0.0  # sd of the page's timer before the refresh picks a change up
    display_scanout_s: float = 0.0  # the display updates its rows top to bottom over this
    gopro_screen_fill: tuple[float, float] = SCREEN_FILL  # the screen's height in the GoPro's
    gopro_shutter_tagged: bool = True  # False: no shutter tag, the aligner must not know it
    pi_sync_fps: float | None = None  # the sync camera's rate during sync phases (dithering)
    timing_field: bool = True  # the screen shows the timing field and ramp beside the marker
    episodes: tuple[tuple[float, float], ...] = ()  # (start, stop) seconds after start
    device_id: str = "pi-synth"
    start_offset_s: float = 0.0  # the session starts this long after the seed's start time
    scene: Scene | None = None  # what the GoPro sees between the sync phases (None: the screen)


@dataclass
class SyntheticSession:
    session_dir: Path  # <root>/sessions/<id>, holding raw/
    screen: SyncScreen
    clock: GoproClock
    session_start_ns: int
    gopro_frames: int
    gopro_fps: float
    spec: SessionSpec
    episode_ns: list[tuple[int, int]] = field(default_factory=list)
    shown: ShowsState | None = None  # the screen as displayed (refresh-drawn), None: `screen`

    def true_session_ns(self, gopro_s: np.ndarray) -> np.ndarray:
        """Session time at which the exposure of the frame's middle row starts (what sync.json
        maps GoPro video time to; with a global shutter, every row's)."""
        mid = np.asarray(gopro_s) + self.spec.gopro_readout_s / 2
        return self.clock.offset_ns + self.clock.scale * mid * 1e9


@dataclass(frozen=True)
class RefreshedScreen(ShowsState):
    """A `SyncScreen` as a display shows it: each change drawn at the next refresh, the
    timing field white for that one refresh."""

    screen: SyncScreen
    refresh_hz: float
    phase_ns: int = 0
    jitter_s: float = 0.0  # sd of the timer's lateness (half-normal) before the refresh
    seed: int = 0

    @property
    def period_ns(self) -> float:
        return 1e9 / self.refresh_hz

    @property
    def windows(self):
        return self.screen.windows

    @property
    def pulse_ns(self) -> int:  # type: ignore[override]
        return round(self.period_ns)

    def _refresh(self, t_ns: int, up: bool) -> int:
        k = (t_ns - self.phase_ns) / self.period_ns  # refreshes fall on whole ns, so round k
        k = math.ceil(k - 1e-6) if up else math.floor(k + 1e-6)
        return self.phase_ns + round(k * self.period_ns)

    def _late_ns(self, t_ns: int) -> int:
        """The timer's lateness for the change scheduled at `t_ns` (a function of t_ns)."""
        if not self.jitter_s:
            return 0
        rng = random.Random(t_ns * 1_000_003 + self.seed)
        return round(abs(rng.gauss(0, self.jitter_s)) * 1e9)

    def _shown_at(self, t_ns: int) -> int:
        return self._refresh(t_ns + self._late_ns(t_ns), up=True)

    def marker_at(self, t_ns: int) -> int | None:
        window = self.period_ns + 6 * self.jitter_s * 1e9
        early = self.screen.changes_between(t_ns - round(window) - 1, t_ns + 1)
        late = [t for t, _ in early if self._shown_at(t) > t_ns]
        return self.screen.marker_at(min(late) - 1 if late else t_ns)

    def changes_between(self, t0_ns: int, t1_ns: int) -> list[tuple[int, int]]:
        window = self.period_ns + 6 * self.jitter_s * 1e9
        early = self.screen.changes_between(t0_ns - round(window) - 1, t1_ns)
        shown = [(self._shown_at(t), m) for t, m in early]
        return [(t, m) for t, m in shown if t0_ns <= t < t1_ns]


def _screen(spec: SessionSpec, start_ns: int) -> SyncScreen:
    windows = [
        (start_ns + 500_000_000, MarkerSchedule.generate(spec.phase_s, spec.seed, spec.dwell_ms))
    ]
    if spec.end_phase:
        t = start_ns + round((spec.duration_s - spec.phase_s - 0.5) * 1e9)
        windows.append((t, MarkerSchedule.generate(spec.phase_s, spec.seed + 7919, spec.dwell_ms)))
    return SyncScreen(tuple(windows))


def _phase_spans(screen: SyncScreen, margin_ns: int = 300_000_000) -> list[tuple[int, int]]:
    return [(s - margin_ns, s + sch.end_ns + margin_ns) for s, sch in screen.windows]


def _pi_times(
    spec: SessionSpec, start_ns: int, rng: random.Random, phases: list[tuple[int, int]]
) -> list[tuple[int, int]]:
    """(true exposure start, logged timestamp) of the sync camera's frames.

    With `spec.pi_sync_fps` the camera runs at that rate inside the sync `phases` (the
    recorder detuning its frame duration so that refresh-locked changes sweep its frames).
    """
    t = start_ns + rng.uniform(0, 1e9 / spec.pi_fps)
    stop = start_ns + spec.duration_s * 1e9
    out = []
    while t < stop:
        if rng.random() >= spec.pi_drop_rate:
            k = round(t)
            out.append((k, k + round(rng.gauss(0, spec.pi_jitter_s * 1e9))))
        in_phase = spec.pi_sync_fps and any(a <= t < b for a, b in phases)
        t += 1e9 / (spec.pi_sync_fps if in_phase else spec.pi_fps)
    return out


def _write_mcap(
    path: Path,
    spec: SessionSpec,
    screen: SyncScreen,
    start_ns: int,
    spans: list[tuple[int, int]] | None,
    episodes: list[tuple[int, int]],
) -> dict[str, int]:
    rng = random.Random(spec.seed)
    view = ScreenView(screen, spec.pi_size, spec.seed + 1, field=spec.timing_field,
                      scanout_ns=round(spec.display_scanout_s * 1e9))  # fmt: skip
    exposure_ns = round((spec.pi_exposure_us or 0.5e6 / spec.pi_fps) * 1e3)
    counts = {"sync": 0, "tactile_left": 0, "tactile_right": 0}
    tactile = {n: _tactile_jpeg(n) for n in ("tactile_left", "tactile_right")}
    writer = SegmentWriter(path)
    events = sorted(
        [(a, i, "start") for i, (a, _) in enumerate(episodes)]
        + [(b, i, "stop") for i, (_, b) in enumerate(episodes)]
    )
    for true_ns, log_ns in _pi_times(spec, start_ns, rng, _phase_spans(screen)):
        while events and events[0][0] <= log_ns:
            t, i, ev = events.pop(0)
            writer.write_episode_event(i, ev, t)
        if spans is None or any(a <= true_ns < b for a, b in spans):
            jpeg = simplejpeg.encode_jpeg(
                view.frame(true_ns, true_ns + exposure_ns)[:, :, None],
                quality=85,
                colorspace="GRAY",
            )
            writer.write_image(SYNC_IMAGE, jpeg, log_ns, log_ns + 2_000_000)
            counts["sync"] += 1
        if spec.tactile:
            for name, jpeg in tactile.items():
                t = log_ns + round(rng.uniform(-2e6, 2e6))
                writer.write_image(STREAM_TOPICS[name], jpeg, t, t + 2_000_000)
                counts[name] += 1
    for t, i, ev in events:
        writer.write_episode_event(i, ev, t)
    writer.close()
    return counts


def _tactile_jpeg(name: str) -> bytes:
    img = np.zeros((60, 80, 3), np.uint8)
    img[:, :, 0 if name.endswith("left") else 2] = 180
    return simplejpeg.encode_jpeg(img, quality=80)


def generate_session(root: Path, spec: SessionSpec) -> SyntheticSession:
    """Write a synthetic session under `root/sessions/<id>/raw/` and return its truth."""
    start_ns = SESSION_EPOCH_NS + spec.seed * 86_400_000_000_000
    start_ns += round(spec.start_offset_s * 1e9)
    started_at = datetime.fromtimestamp(start_ns / 1e9, UTC)
    session_id = session_id_for(spec.device_id, started_at)
    raw = Path(root) / "sessions" / session_id / "raw"
    (raw / "gopro").mkdir(parents=True, exist_ok=False)
    screen = _screen(spec, start_ns)
    spans = _phase_spans(screen) if spec.dense_only_in_phases else None
    episodes = [(start_ns + round(a * 1e9), start_ns + round(b * 1e9)) for a, b in spec.episodes]
    seg = raw / segment_name(0)
    shown = screen
    if spec.display_hz:
        phase = random.Random(spec.seed).randrange(round(1e9 / spec.display_hz))
        shown = RefreshedScreen(
            screen, spec.display_hz, start_ns + phase, spec.display_jitter_s, spec.seed
        )
    counts = _write_mcap(seg, spec, shown, start_ns, spans, episodes)
    clock = GoproClock(start_ns + round(spec.gopro_delay_s * 1e9), spec.drift_ppm)
    n = int((spec.duration_s - spec.gopro_delay_s) * float(video_rate(spec.gopro_fps)))
    frames = gopro_frames(
        shown,
        clock,
        n,
        size=spec.gopro_size,
        fps=spec.gopro_fps,
        exposure_s=spec.gopro_exposure_s,
        seed=spec.seed + 2,
        keep=spans,
        scene=spec.scene,
        field=spec.timing_field,
        readout_s=spec.gopro_readout_s,
        scanout_s=spec.display_scanout_s,
        fill=spec.gopro_screen_fill,
    )
    write_gopro_chapters(
        frames,
        raw / "gopro",
        spec.gopro_size,
        spec.gopro_fps,
        spec.gopro_exposure_s if spec.gopro_shutter_tagged else None,
        recording=1 + spec.seed % 9000,
        chapter_frames=spec.chapter_frames,
    )
    _write_session_manifest(raw, session_id, started_at, start_ns, spec, counts, episodes, seg)
    return SyntheticSession(
        raw.parent,
        screen,
        clock,
        start_ns,
        n,
        float(video_rate(spec.gopro_fps)),
        spec,
        episodes,
        shown,
    )


def _write_session_manifest(
    raw, session_id, started_at, start_ns, spec, counts, episodes, seg
) -> None:
    streams = [
        StreamInfo(
            name="sync",
            topic=SYNC_IMAGE,
            width=spec.pi_size[0],
            height=spec.pi_size[1],
            fps=spec.pi_fps,
            exposure_us=spec.pi_exposure_us,
            frames=counts["sync"],
        )
    ]
    if spec.tactile:
        streams += [
            StreamInfo(
                name=n,
                topic=STREAM_TOPICS[n],
                width=80,
                height=60,
                fps=spec.pi_fps,
                frames=counts[n],
            )
            for n in ("tactile_left", "tactile_right")
        ]
    manifest = SessionManifest(
        session_id=session_id,
        device_id=spec.device_id,
        started_at=started_at,
        ended_at=datetime.fromtimestamp(start_ns / 1e9 + spec.duration_s, UTC),
        clock=ClockInfo(realtime_minus_monotonic_ns=start_ns - 1_000_000_000),
        streams=streams,
        episodes=[Episode(index=i, start_ns=a, stop_ns=b) for i, (a, b) in enumerate(episodes)],
        segments=[SegmentInfo(file=seg.name, sha256=file_sha256(seg), bytes=seg.stat().st_size)],
    )
    write_manifest(raw, manifest)


# --- finger markers ------------------------------------------------------------------


def render_finger_frame(
    width_m: float,
    fisheye,
    *,
    ids: tuple[int, int] = (0, 1),
    marker_m: float = 0.016,
    depth_m: float = 0.072,
    drop: tuple[bool, bool] = (False, False),
) -> np.ndarray:
    """A fisheye frame with the two finger markers `width_m` apart (x), facing the camera.

    `fisheye` is a `server.pipeline.gripper.Fisheye`; `drop` hides the left/right marker.
    """
    w, h = fisheye.size
    img = np.full((h, w), 90, np.uint8)
    side = marker_m * 8 / 6  # the rendered square includes one module of quiet zone
    for marker_id, x, hidden in zip(ids, (-width_m / 2, width_m / 2), drop, strict=True):
        if hidden:
            continue
        half = side / 2
        corners = np.array(
            [[x - half, 0.025 - half, depth_m], [x + half, 0.025 - half, depth_m],
             [x + half, 0.025 + half, depth_m], [x - half, 0.025 + half, depth_m]],
            np.float64,
        ).reshape(1, 4, 3)  # fmt: skip
        pts, _ = cv2.fisheye.projectPoints(corners, np.zeros(3), np.zeros(3), fisheye.K, fisheye.D)
        tile = render_finger_marker(marker_id)
        n = tile.shape[0]
        src = np.array([[0, 0], [n, 0], [n, n], [0, n]], np.float32)
        hmg = cv2.getPerspectiveTransform(src, pts.reshape(4, 2).astype(np.float32))
        warped = cv2.warpPerspective(tile, hmg, (w, h), flags=cv2.INTER_AREA)
        mask = cv2.warpPerspective(np.full_like(tile, 255), hmg, (w, h))
        img = np.where(mask > 127, warped, img)
    return cv2.GaussianBlur(img, (0, 0), 0.7)


@lru_cache(maxsize=8)
def render_finger_marker(marker_id: int) -> np.ndarray:
    return render_marker(marker_id, 400, FINGER_DICTIONARY)


def render_gripper_clip(
    out_dir: Path,
    widths_m: list[float],
    fisheye,
    *,
    hidden: dict[int, tuple[bool, bool]] | None = None,
    fps: float = 59.94,
    recording: int = 1,
) -> list[Path]:
    """A GoPro clip of the finger markers at the given widths, one frame per width."""
    hidden = hidden or {}
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    frames = (
        (i, render_finger_frame(wm, fisheye, drop=hidden.get(i, (False, False))))
        for i, wm in enumerate(widths_m)
    )
    return write_gopro_chapters(frames, out_dir, fisheye.size, fps, 1 / 240, recording)


def finger_scene(fisheye: Fisheye, width_at: Callable[[int], float]) -> Scene:
    """The finger markers `width_at(session ns)` metres apart, as the GoPro sees them."""

    @lru_cache(maxsize=256)
    def frame(width_um: int) -> np.ndarray:  # a held width is rendered once
        return render_finger_frame(width_um * 1e-6, fisheye)

    return lambda t_ns: frame(round(width_at(t_ns) * 1e6))


# A GoPro-like fisheye at 2.7K in UMI's OpenICC JSON format (made up, near a HERO9's).
SYNTHETIC_INTRINSICS: dict = {
    "intrinsic_type": "FISHEYE",
    "image_width": 2704,
    "image_height": 2028,
    "fps": 59.94,
    "intrinsics": {
        "focal_length": 800.0,
        "aspect_ratio": 1.0,
        "principal_pt_x": 1352.0,
        "principal_pt_y": 1014.0,
        "radial_distortion_1": -0.02,
        "radial_distortion_2": -0.02,
        "radial_distortion_3": 0.0017,
        "radial_distortion_4": -0.0002,
        "skew": 0.0,
    },
}


def write_gripper_config(
    directory: Path, size: tuple[int, int], range_m: tuple[float, float] = (0.02, 0.09)
) -> Fisheye:
    """A gripper config as UMI's files give it (`aruco_config.yaml`, `gopro_intrinsics.json`)
    plus a `calibration.mp4` of the fingers closing to `range_m[0]` and opening to
    `range_m[1]`, all for a GoPro video of `size`. Returns the camera (a `Fisheye`)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    aruco = {"aruco_dict": {"predefined": "DICT_4X4_50"}, "marker_size_map": {0: 0.016, 1: 0.016}}
    (directory / ARUCO_CONFIG).write_text(yaml.safe_dump(aruco))
    (directory / INTRINSICS).write_text(json.dumps(SYNTHETIC_INTRINSICS, indent=2))
    fisheye = fisheye_for(SYNTHETIC_INTRINSICS, size)
    widths = list(np.linspace(range_m[0], range_m[1], 8))
    (clip,) = render_gripper_clip(directory / "calibration-clip", widths, fisheye)
    clip.replace(directory / CALIBRATION_CLIP)
    (directory / "calibration-clip").rmdir()
    return fisheye
