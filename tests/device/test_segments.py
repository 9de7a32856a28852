"""Segments: a new one past `segment_bytes`, each listed with its SHA-256 and size."""

from __future__ import annotations

from device.recorder import Recorder
from shared.manifest import read_manifest
from shared.mcapio import file_sha256, is_complete, read_session_images, session_segments


def test_segments_rotate_and_are_hashed(make_config, wait_for):
    config = make_config(thresholds={"segment_bytes": "1MiB"}, start_session_at_boot=True)
    recorder = Recorder(config, write_status_file=False)
    recorder.start()
    wait_for(lambda: recorder.session is not None, what="session")
    session = recorder.session
    wait_for(lambda: len(session_segments(session.dir)) >= 4, what="four segments")
    recorder.shutdown()
    manifest = read_manifest(session.dir)
    files = [p.name for p in session_segments(session.dir)]
    assert [s.file for s in manifest.segments] == files
    for seg in manifest.segments:
        path = session.dir / seg.file
        assert is_complete(path)
        assert seg.sha256 == file_sha256(path) and seg.bytes == path.stat().st_size
        assert seg.bytes < (1 << 20) + 2 * (1 << 20)  # rotated within about a chunk
    for stream in manifest.streams:
        times = [f.log_time_ns for f in read_session_images(session.dir, stream.topic)]
        assert len(times) == stream.frames and times == sorted(times)
        steps = {round((b - a) * 30 / 1e9) for a, b in zip(times, times[1:], strict=False)}
        assert steps <= {1} | set(range(2, 2 + stream.drops))  # no frame lost at a boundary
    assert manifest.end_reason == "shutdown"


def test_status_reports_session_episode_fps_and_disk(make_config, rig_factory, wait_for):
    from typer.testing import CliRunner

    from device.cli import app

    config = make_config()
    path = config.data_dir.parent / "device.toml"
    path.write_text(f'data_dir = "{config.data_dir}"\n')
    rig = rig_factory(config)
    rig.recorder.start()
    rig.press()
    wait_for(lambda: rig.recorder.session is not None, what="session")
    rig.press()

    def status() -> dict:
        import json

        result = CliRunner().invoke(app, ["status", "-c", str(path)])
        return json.loads(result.stdout) if result.stdout else {}

    wait_for(
        lambda: (
            status().get("episode") == 0 and all(s["fps"] > 5 for s in status().get("streams", []))
        ),
        what="status with fps",
    )
    current = status()
    assert current["running"] and current["state"] == "episode"
    assert current["session_id"] == rig.recorder.session.id
    assert [s["name"] for s in current["streams"]] == ["sync", "tactile_left", "tactile_right"]
    assert all(s["frames"] > 0 and s["drops"] >= 0 and s["connected"] for s in current["streams"])
    assert current["free_bytes"] > 0


def test_full_queues_are_counted_as_drops(make_config, wait_for):
    """Cameras faster than the disk: every frame is either written or counted as a drop."""
    from device.sources.synthetic import SyntheticOptions, SyntheticSource

    def factory(camera, clock):
        opts = SyntheticOptions(pattern="preencoded", realtime=False, max_frames=600)
        return SyntheticSource(camera.name, 640, 480, 30, clock, opts)

    config = make_config(thresholds={"queue_frames": 2}, start_session_at_boot=True)
    recorder = Recorder(config, source_factory=factory, write_status_file=False)
    recorder.start()
    wait_for(lambda: recorder.session is not None, what="session")
    session = recorder.session
    wait_for(lambda: not any(c.is_alive() for c in session.captures), what="sources done")
    recorder.shutdown()
    manifest = read_manifest(session.dir)
    assert sum(s.drops for s in manifest.streams) > 0
    for stream in manifest.streams:
        assert stream.frames + stream.drops == 600
        on_disk = list(read_session_images(session.dir, stream.topic))
        assert len(on_disk) == stream.frames
