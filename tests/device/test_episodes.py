"""Scripted presses through gpiozero's MockFactory give the right episodes, in the MCAP
(opened with the plain `mcap` reader and the protobuf decoder) and in the manifest."""

from __future__ import annotations

import json

import pytest
import simplejpeg
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from device.recorder import RecorderState
from shared import topics
from shared.manifest import read_manifest
from shared.mcapio import file_sha256, is_complete
from synth.recorded import record_synthetic_session


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    data = tmp_path_factory.mktemp("synthetic")
    return record_synthetic_session(
        data, episodes=2, episode_s=0.8, sync_window_s=1.5, pause_s=0.4, long_press_s=0.5
    )


def test_manifest_has_the_scripted_episodes(synthetic):
    manifest = read_manifest(synthetic.session_dir)
    assert manifest.ended_at is not None and manifest.end_reason == "button"
    assert [e.index for e in manifest.episodes] == [0, 1]
    for episode in manifest.episodes:
        assert episode.stop_ns is not None
        assert 0.4e9 < episode.stop_ns - episode.start_ns < 2.5e9  # pressed 0.8 s apart
    assert manifest.episodes[0].stop_ns < manifest.episodes[1].start_ns
    assert [s.name for s in manifest.streams] == ["sync", "tactile_left", "tactile_right"]
    assert manifest.streams[0].exposure_us == 2000
    for segment in manifest.segments:
        path = synthetic.session_dir / segment.file
        assert is_complete(path)
        assert file_sha256(path) == segment.sha256 and path.stat().st_size == segment.bytes


def test_mcap_opens_with_plain_reader_and_foxglove_schema(synthetic):
    manifest = read_manifest(synthetic.session_dir)
    images: dict[str, list] = {}
    events = []
    image_topics = [s.topic for s in manifest.streams]
    for segment in manifest.segments:
        with open(synthetic.session_dir / segment.file, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for schema, channel, message, decoded in reader.iter_decoded_messages(
                topics=image_topics
            ):
                assert schema.name == "foxglove.CompressedImage"
                assert type(decoded).__name__ == "CompressedImage" and decoded.format == "jpeg"
                assert decoded.timestamp.ToNanoseconds() == message.log_time
                images.setdefault(channel.topic, []).append((message.log_time, decoded.data))
            f.seek(0)
            for schema, channel, message in make_reader(f).iter_messages(topics=[topics.EPISODE]):
                assert schema.name == "vitamin.EpisodeEvent" and channel.message_encoding == "json"
                events.append((json.loads(message.data), message.log_time))
    assert [e for e, _ in events] == [
        {"episode": 0, "event": "start"},
        {"episode": 0, "event": "stop"},
        {"episode": 1, "event": "start"},
        {"episode": 1, "event": "stop"},
    ]
    marks = [(e.start_ns, e.stop_ns) for e in manifest.episodes]
    assert [t for _, t in events] == [t for pair in marks for t in pair]
    for stream in manifest.streams:
        frames = images[stream.topic]
        assert len(frames) == stream.frames > 0
        times = [t for t, _ in frames]
        assert times == sorted(times)
        # the episodes lie inside the recorded span of every stream
        assert times[0] < marks[0][0] and marks[-1][1] < times[-1]
        height, width, _, _ = simplejpeg.decode_jpeg_header(frames[0][1])
        assert (width, height) == (640, 480)


def test_frames_plus_drops_cover_the_driver_sequence(synthetic):
    manifest = read_manifest(synthetic.session_dir)
    for stream in manifest.streams:
        span_s = (synthetic.sync_windows_ns[1][1] - synthetic.sync_windows_ns[0][0]) / 1e9
        assert stream.frames + stream.drops >= span_s * stream.fps * 0.9


def test_short_press_toggles_and_long_press_stops_open_episode_first(
    make_config, rig_factory, wait_for
):
    rig = rig_factory(make_config())
    rig.recorder.start()
    assert rig.recorder.state == RecorderState.IDLE
    rig.press()  # no session: starts one
    wait_for(lambda: rig.recorder.state == RecorderState.SESSION, what="session")
    wait_for(lambda: rig.frames("sync") > 3, what="frames")
    rig.press()
    wait_for(lambda: rig.recorder.state == RecorderState.EPISODE, what="episode")
    wait_for(lambda: rig.frames("sync") > 10, what="frames in the episode")
    rig.long_press()  # ends the session; the open episode is stopped first
    wait_for(lambda: rig.recorder.finished, what="session end")
    manifest = rig.recorder.finished[-1]
    assert rig.recorder.state == RecorderState.IDLE
    assert manifest.end_reason == "button"
    assert len(manifest.episodes) == 1 and manifest.episodes[0].stop_ns is not None
    session_dir = rig.config.data_dir / manifest.session_id
    assert read_manifest(session_dir).episodes == manifest.episodes
    # the stop is the long press's time (its first edge), before the session's end
    assert manifest.episodes[0].stop_ns < int(manifest.ended_at.timestamp() * 1e9)
    # with no session, a short press starts a new one
    rig.press()
    wait_for(lambda: rig.recorder.session is not None, what="second session")
    assert rig.recorder.session.id != manifest.session_id


def test_sync_camera_films_the_screen_of_the_session(synthetic):
    """What another engineer renders as the GoPro clip (`synthetic.screen`) is what the
    recorded sync stream shows: same marker ids at the same session times."""
    import cv2
    import numpy as np

    from shared.mcapio import read_session_images

    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000))
    (a0, a1), (b0, b1) = synthetic.sync_windows_ns
    frames = list(read_session_images(synthetic.session_dir, topics.SYNC_IMAGE))
    inside = [f for f in frames if a0 <= f.log_time_ns < a1 or b0 <= f.log_time_ns < b1]
    outside = [f for f in frames if a1 + 1e8 < f.log_time_ns < b0 - 1e8]
    assert len(inside) > 60 and outside

    def ids(jpeg: bytes) -> list[int]:
        gray = simplejpeg.decode_jpeg(jpeg, colorspace="GRAY")[..., 0]
        found = detector.detectMarkers(gray)[1]
        return [] if found is None else [int(i) for i in np.asarray(found).ravel()]

    matches = sum(ids(f.jpeg) == [synthetic.screen.marker_at(f.log_time_ns)] for f in inside)
    assert matches >= 0.9 * len(inside)  # a 2 ms exposure rarely straddles a change
    assert all(ids(f.jpeg) == [] for f in outside[::10])  # no screen between the phases
    seen = {synthetic.screen.marker_at(f.log_time_ns) for f in inside}
    assert all(100 <= i <= 999 for i in seen) and len(seen) > 15
