"""An unplugged camera: the other streams keep recording, the gap is recorded, and the
camera is picked up again when it is back."""

from __future__ import annotations

import time

from device.sources.synthetic import Plug, SyntheticOptions, SyntheticSource
from shared.manifest import read_manifest
from shared.mcapio import read_session_images


def test_unplug_records_gap_and_reconnects(make_config, rig_factory, wait_for):
    plug = Plug()

    def factory(camera, clock):
        options = SyntheticOptions(plug=plug if camera.name == "tactile_left" else None)
        return SyntheticSource(camera.name, 320, 240, 30, clock, options)

    rig = rig_factory(make_config(), source_factory=factory)
    rig.recorder.start()
    rig.press()
    wait_for(lambda: rig.frames("tactile_left") > 10, what="frames")
    session = rig.recorder.session
    plug.unplug()
    wait_for(lambda: read_manifest(session.dir).gaps, what="a gap in the manifest")
    gap = read_manifest(session.dir).gaps[0]
    assert gap.stream == "tactile_left" and gap.stop_ns is None and "unplugged" in gap.reason
    left, right = rig.frames("tactile_left"), rig.frames("tactile_right")
    wait_for(lambda: rig.frames("tactile_right") > right + 20, what="other streams going on")
    assert rig.frames("tactile_left") == left  # nothing from the unplugged camera
    time.sleep(0.3)
    plug.replug()
    wait_for(lambda: rig.frames("tactile_left") > left + 10, what="reconnect")
    rig.long_press()
    wait_for(lambda: rig.recorder.finished, what="session end")
    manifest = read_manifest(session.dir)
    (gap,) = manifest.gaps
    assert gap.stop_ns is not None and gap.stop_ns - gap.start_ns > 0.5e9
    times = [f.log_time_ns for f in read_session_images(session.dir, "/tactile/left/image")]
    assert not any(gap.start_ns < t < gap.stop_ns for t in times)
    assert times[0] < gap.start_ns and times[-1] > gap.stop_ns
    others = [f.log_time_ns for f in read_session_images(session.dir, "/tactile/right/image")]
    assert sum(gap.start_ns < t < gap.stop_ns for t in others) > 10  # kept recording
    left_stream = next(s for s in manifest.streams if s.name == "tactile_left")
    assert left_stream.frames == len(times)
