"""One recording session on disk: its folder, live manifest, capture threads and writer."""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from device.capture import CaptureThread
from device.config import CameraConfig, DeviceConfig
from device.inbox import EpisodeMark, Inbox
from device.manifest_store import ManifestStore, StreamCounters
from device.sources import Source
from device.writer import DiskFree, WriterThread
from shared.clock import SessionClock, datetime_from_ns
from shared.manifest import (
    DEFAULT_TIMESTAMP,
    ClockInfo,
    Episode,
    SessionManifest,
    StreamInfo,
    session_id_for,
)

log = logging.getLogger("vitamin.session")

SourceFactory = Callable[[CameraConfig, SessionClock], Source]


def software_version() -> str:
    try:
        return f"vitamin {version('vitamin')}"
    except PackageNotFoundError:
        return "vitamin (not installed)"


def new_session_dir(data_dir: Path, device_id: str, clock: SessionClock) -> Path:
    """`<data_dir>/<device>-<UTC time>`, with `-1`, `-2`... if that second is taken."""
    base = session_id_for(device_id, datetime_from_ns(clock.now_ns()))
    for n in range(1000):
        path = Path(data_dir) / (base if n == 0 else f"{base}-{n}")
        try:
            path.mkdir(parents=True)
            return path
        except FileExistsError:
            continue
    raise FileExistsError(f"no free session folder name for {base}")


class Session:
    def __init__(
        self,
        config: DeviceConfig,
        clock: SessionClock,
        source_factory: SourceFactory,
        disk_free: DiskFree,
        on_disk_full: Callable[[int], None],
        on_failure: Callable[[BaseException], None],
    ) -> None:
        self.config = config
        self.clock = clock
        self.dir = new_session_dir(config.data_dir, config.device_id, clock)
        self.counters = [StreamCounters(c.name, c.topic or "") for c in config.cameras]
        manifest = SessionManifest(
            session_id=self.dir.name,
            device_id=config.device_id,
            started_at=datetime_from_ns(clock.now_ns()),
            clock=ClockInfo(realtime_minus_monotonic_ns=clock.realtime_minus_monotonic_ns),
            streams=[stream_info(c) for c in config.cameras],
            software_version=software_version(),
            recorder={"pid": os.getpid(), "flush_interval_s": config.thresholds.flush_interval_s},
        )
        self.store = ManifestStore(self.dir, manifest, self.counters)
        self.inbox = Inbox([c.name for c in config.cameras], config.thresholds.queue_frames)
        self.writer = WriterThread(
            self.dir,
            self.store,
            self.counters,
            self.inbox,
            clock,
            config.thresholds,
            disk_free,
            on_disk_full,
            on_failure,
        )
        self.captures = [
            CaptureThread(
                source_factory(cam, clock),
                counters,
                self.inbox,
                self.store,
                clock,
                config.thresholds.reconnect_interval_s,
            )
            for cam, counters in zip(config.cameras, self.counters, strict=True)
        ]
        self.open_episode: int | None = None
        self.episodes = 0

    @property
    def id(self) -> str:
        return self.dir.name

    def start(self) -> None:
        self.store.update()
        self.writer.start()
        self._set_rates(in_episode=False)  # a session opens with its first sync phase
        for capture in self.captures:
            capture.start()
        log.info("session %s started (%d camera(s))", self.id, len(self.captures))

    def _set_rates(self, in_episode: bool) -> None:
        """Cameras with a `phase_fps` run at it outside episodes (the sync phases: the
        page's changes then sweep their frames) and at `fps` within them."""
        for cam, capture in zip(self.config.cameras, self.captures, strict=True):
            if cam.phase_fps is None or cam.phase_fps == cam.fps:
                continue
            fps = cam.fps if in_episode else cam.phase_fps
            if not capture.source.set_frame_rate(fps):
                log.warning("%s: cannot change its frame rate while streaming", cam.name)

    def start_episode(self, t_ns: int) -> int:
        self._set_rates(in_episode=True)
        index = self.episodes
        self.store.update(lambda m: m.episodes.append(Episode(index=index, start_ns=t_ns)))
        self.inbox.put_event(EpisodeMark(index, "start", t_ns))
        self.open_episode, self.episodes = index, index + 1
        log.info("episode %d started", index)
        return index

    def stop_episode(self, t_ns: int) -> None:
        index, self.open_episode = self.open_episode, None
        if index is None:
            return

        def stop(m: SessionManifest) -> None:
            m.episodes[index].stop_ns = max(t_ns, m.episodes[index].start_ns)

        self.store.update(stop)
        self.inbox.put_event(EpisodeMark(index, "stop", t_ns))
        self._set_rates(in_episode=False)
        log.info("episode %d stopped", index)

    def stop(self, reason: str) -> SessionManifest:
        """Stop an open episode, the cameras and the writer; close the manifest."""
        now = self.clock.now_ns()
        self.stop_episode(now)
        for capture in self.captures:
            capture.stop_event.set()
        for capture in self.captures:
            capture.join(timeout=10)
        self.inbox.close()
        self.writer.join(timeout=120)
        self.writer.finish()
        end = self.clock.now_ns()

        def close(m: SessionManifest) -> None:
            for gap in m.gaps:
                if gap.stop_ns is None:
                    gap.stop_ns = end
            m.ended_at = datetime_from_ns(end)
            m.end_reason = reason

        self.store.update(close)
        manifest = self.store.snapshot()
        log.info(
            "session %s ended (%s): %s",
            self.id,
            reason,
            ", ".join(f"{s.name} {s.frames} frames/{s.drops} drops" for s in manifest.streams),
        )
        return manifest


def stream_info(camera: CameraConfig) -> StreamInfo:
    return StreamInfo(
        name=camera.name,
        topic=camera.topic or "",
        width=camera.width,
        height=camera.height,
        fps=camera.fps,
        phase_fps=camera.phase_fps if camera.phase_fps != camera.fps else None,
        exposure_us=camera.exposure_us,
        source=camera.source,
        timestamp=camera.timestamp or DEFAULT_TIMESTAMP[camera.source],
        readout_us=camera.readout_us,
        latency_ns=camera.latency_ns,
    )
