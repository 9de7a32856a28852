"""Camera sources behind one interface (`Source`, `Frame`); `make_source` builds one from config."""

from __future__ import annotations

from device.config import CameraConfig
from device.sources.base import Frame, Source, SourceError, SourceGone
from shared.clock import SessionClock

__all__ = ["Frame", "Source", "SourceError", "SourceGone", "make_source"]


def make_source(camera: CameraConfig, clock: SessionClock) -> Source:
    """The source a camera config describes, its timestamps in `clock`."""
    size = (camera.width, camera.height)
    if camera.source == "v4l2":
        from device.sources.v4l2 import V4L2Source

        assert camera.device is not None  # the config validator guarantees it
        return V4L2Source(
            camera.name, camera.device, *size, camera.fps, clock, exposure_us=camera.exposure_us
        )
    if camera.source == "picamera2":
        from device.sources.picamera2 import Picamera2Source

        return Picamera2Source(
            camera.name, camera.camera_num, *size, camera.fps, clock, exposure_us=camera.exposure_us
        )
    if camera.source == "replay":
        from device.sources.replay import ReplaySource

        assert camera.replay_path is not None
        return ReplaySource(camera.name, camera.replay_path, clock, topic=camera.topic, size=size)
    from device.sources.synthetic import SyntheticOptions, SyntheticSource

    return SyntheticSource(
        camera.name,
        *size,
        camera.fps,
        clock,
        SyntheticOptions(
            pattern=camera.pattern,
            screen=_endless_screen(clock) if camera.pattern == "sync" else None,
            exposure_us=camera.exposure_us,
            latency_ns=camera.synthetic_latency_ns,
        ),
    )


def _endless_screen(clock: SessionClock):
    """A sync screen that shows markers for an hour from now (config-driven synthetic sync)."""
    from shared.sync_markers import MarkerSchedule, SyncScreen

    return SyncScreen(((clock.now_ns(), MarkerSchedule.generate(3600, seed=0)),))
