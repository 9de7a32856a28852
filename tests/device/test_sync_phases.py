"""The recorder detunes the sync camera outside episodes (where the sync phases are) and
runs it at its nominal rate within them; the manifest says both, and what its timestamps
mark. Real recorder, real threads, synthetic cameras honouring `set_frame_rate`."""

from __future__ import annotations

import numpy as np

from device.config import SYNC_PHASE_FPS
from device.sources.synthetic import SyntheticOptions, SyntheticSource
from shared.clock import SessionClock
from shared.manifest import read_manifest
from shared.mcapio import read_session_images
from shared.topics import SYNC_IMAGE

MARGIN_FRAMES = 15  # intervals this close to an episode edge may be at either rate


def test_set_frame_rate_takes_effect_after_the_next_frame():
    """The next frame is already due at the old rate (a sensor already exposing it)."""
    source = SyntheticSource(
        "sync", 64, 48, 30, SessionClock(0), SyntheticOptions(realtime=False, max_frames=20)
    )
    source.open()
    times = []
    for frame in source.frames():
        times.append(frame.t_ns)
        if frame.seq == 9:
            assert source.set_frame_rate(25.0)
    d = np.diff(times)
    assert np.all(np.abs(d[:10] - 1e9 / 30) <= 1) and np.all(np.abs(d[10:] - 1e9 / 25) <= 1)


def test_sync_camera_is_detuned_outside_episodes_only(make_config, rig_factory, wait_for):
    config = make_config()
    assert config.cameras[0].phase_fps == SYNC_PHASE_FPS  # the sync camera's default
    assert config.cameras[1].phase_fps is None  # the tactile cameras keep their rate
    rig = rig_factory(config)
    rig.recorder.start()
    rig.press()  # a session: its first sync phase
    for _ in range(2):  # episode on, then off (the end sync phase)
        n = rig.frames("sync")
        wait_for(lambda n=n: rig.frames("sync") >= n + 3 * MARGIN_FRAMES, what="sync frames")
        rig.press()
    n = rig.frames("sync")
    wait_for(lambda: rig.frames("sync") >= n + 3 * MARGIN_FRAMES, what="sync frames")
    session_dir = rig.recorder.session.dir
    rig.long_press()
    wait_for(lambda: rig.recorder.finished, what="session end")
    manifest = read_manifest(session_dir)
    stream = manifest.streams[0]
    assert (stream.fps, stream.phase_fps) == (30.0, SYNC_PHASE_FPS)
    assert (stream.source, stream.timestamp) == ("synthetic", "exposure_start")
    assert manifest.streams[1].phase_fps is None
    times = np.array([f.log_time_ns for f in read_session_images(session_dir, SYNC_IMAGE)])
    (episode,) = manifest.episodes
    d = np.diff(times).astype(float)
    mid = times[:-1]
    one = d < 1.5e9 / 30  # consecutive frames (no drop between)
    margin = MARGIN_FRAMES * 1e9 / 30
    inside = (mid > episode.start_ns + margin) & (mid < episode.stop_ns - margin)
    outside = (mid < episode.start_ns - margin) | (mid > episode.stop_ns + margin)
    assert inside.sum() > MARGIN_FRAMES and outside.sum() > 2 * MARGIN_FRAMES
    assert np.all(np.abs(d[inside & one] - 1e9 / 30) <= 2)
    assert np.all(np.abs(d[outside & one] - 1e9 / SYNC_PHASE_FPS) <= 2)
