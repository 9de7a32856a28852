"""Recorder benchmark (`make bench`, or `python -m bench.bench_recorder [--quick]`).

1. Write path at full speed: three synthetic cameras hand out pre-encoded 640x480 JPEGs
   (~30 KB) as fast as they can; frames/s the recorder gets into MCAP (incl. fsync) against
   the raw `mcap` Writer writing the same message bytes in the same run (the limit), and a
   plain file write of those bytes (the disk).
2. Nominal load: 3 streams x 30 FPS in real time for 60 s (`--quick`: 10 s): drops, CPU
   time of the whole process (recorder + the cheap synthetic cameras) as a fraction of one
   core, capture-to-disk latency (capture time to the fsync that made the frame durable).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import threading
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer

from device.config import CameraConfig, DeviceConfig, Thresholds
from device.recorder import Recorder
from device.sources.synthetic import SyntheticOptions, SyntheticSource
from shared.clock import SessionClock
from shared.mcapio import CHUNK_SIZE, encode_compressed_image

OUT = Path(__file__).resolve().parent / "out"
STREAMS = ("sync", "tactile_left", "tactile_right")


def _config(data_dir: Path, queue_frames: int = 90) -> DeviceConfig:
    return DeviceConfig(
        device_id="bench",
        data_dir=data_dir,
        start_session_at_boot=True,
        cameras=[CameraConfig(name=n, source="synthetic") for n in STREAMS],
        thresholds=Thresholds(free_space_floor=0, free_space_warn=0, queue_frames=queue_frames),
    )


def _jpegs() -> list[bytes]:
    source = SyntheticSource(
        "x",
        640,
        480,
        30,
        SessionClock.start(),
        SyntheticOptions(pattern="preencoded", realtime=False, max_frames=30),
    )
    source.open()
    return [f.jpeg for f in source.frames()]


def _raw_limit(work: Path, jpegs: list[bytes], n: int) -> tuple[float, float]:
    """(frames/s through the bare mcap Writer, frames/s of a plain file write), same bytes."""
    t0 = 1_765_620_000_000_000_000
    messages = [encode_compressed_image(jpegs[i % len(jpegs)], t0 + i) for i in range(n)]
    path = work / "raw.mcap"
    start = time.perf_counter()
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.NONE)
        writer.start()
        schema = writer.register_schema("foxglove.CompressedImage", "protobuf", b"")
        channels = [writer.register_channel(f"/s{i}", "protobuf", schema) for i in range(3)]
        for i, data in enumerate(messages):
            writer.add_message(channels[i % 3], t0 + i, data, t0 + i)
        writer.finish()
        f.flush()
        os.fsync(f.fileno())
    mcap_fps = n / (time.perf_counter() - start)
    path.unlink()
    start = time.perf_counter()
    with open(path, "wb") as f:
        for data in messages:
            f.write(data)
        f.flush()
        os.fsync(f.fileno())
    disk_fps = n / (time.perf_counter() - start)
    path.unlink()
    return mcap_fps, disk_fps


def _full_speed(work: Path, per_stream: int) -> tuple[float, float, int, int]:
    """(frames/s through the recorder into MCAP, session start s, frames written, dropped).

    The cameras hand out frames as fast as they can into queues deep enough to hold them
    all, so the writer never waits and nothing is dropped. The clock runs from the first
    frame written until the writer has closed the segment (final fsync included, as for the
    raw limit); the one-off session start (folder, manifest, threads) is reported apart.
    """

    def factory(camera, clock):
        opts = SyntheticOptions(pattern="preencoded", realtime=False, max_frames=per_stream)
        return SyntheticSource(camera.name, 640, 480, 30, clock, opts)

    config = _config(work, queue_frames=per_stream + 1)
    recorder = Recorder(config, source_factory=factory, write_status_file=False)
    recorder.config.data_dir.mkdir(parents=True)
    requested = time.perf_counter()
    recorder.start()
    while recorder.session is None or recorder.session.counters[0].frames == 0:
        time.sleep(0.0002)
    start = time.perf_counter()
    session = recorder.session
    while sum(c.frames for c in session.counters) < 3 * per_stream:
        time.sleep(0.002)
    stopper = threading.Thread(target=recorder.shutdown)
    stopper.start()
    session.writer.join()
    elapsed = time.perf_counter() - start
    stopper.join()
    manifest = recorder.finished[-1]
    written = sum(s.frames for s in manifest.streams)
    drops = sum(s.drops for s in manifest.streams)
    return written / elapsed, start - requested, written, drops


def _nominal(work: Path, seconds: float) -> dict:
    def factory(camera, clock):
        return SyntheticSource(
            camera.name, 640, 480, 30, clock, SyntheticOptions(pattern="preencoded")
        )

    recorder = Recorder(_config(work / "nominal"), source_factory=factory, write_status_file=False)
    recorder.start()
    while recorder.session is None:
        time.sleep(0.01)
    time.sleep(1.0)  # warm up: threads started, first chunk written
    session = recorder.session
    session.writer.latencies_ns.clear()
    cpu0, wall0 = time.process_time(), time.perf_counter()
    frames0 = sum(c.frames for c in session.counters)
    time.sleep(seconds)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    frames = sum(c.frames for c in session.counters) - frames0
    latencies = sorted(session.writer.latencies_ns)
    recorder.shutdown()
    manifest = recorder.finished[-1]
    return {
        "seconds": wall,
        "fps": frames / wall,
        "drops": sum(s.drops for s in manifest.streams),
        "cpu_core_fraction": cpu / wall,
        "latency_median_ms": statistics.median(latencies) / 1e6,
        "latency_p99_ms": latencies[int(0.99 * (len(latencies) - 1))] / 1e6,
        "latency_max_ms": latencies[-1] / 1e6,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="nominal load for 10 s, not 60 s")
    parser.add_argument("--repeat", type=int, default=5, help="paired write-path runs")
    parser.add_argument("--frames", type=int, default=9000, help="frames in the write-path test")
    args = parser.parse_args(argv if argv is not None else [])
    OUT.mkdir(exist_ok=True)
    work = Path(tempfile.mkdtemp(dir=OUT))
    try:
        jpegs = _jpegs()
        size = statistics.mean(len(j) for j in jpegs)
        print(
            f"cpus {os.cpu_count()}, load average {os.getloadavg()[0]:.1f}, "
            f"JPEG {size / 1000:.1f} KB, work dir {work}"
        )
        # interleaved repeats, medians: the machine is shared and noisy
        runs = []
        for i in range(args.repeat):
            mcap_fps, disk_fps = _raw_limit(work, jpegs, args.frames)
            rec_fps, startup_s, written, drops = _full_speed(work / f"run{i}", args.frames // 3)
            shutil.rmtree(work / f"run{i}")
            runs.append((mcap_fps, disk_fps, rec_fps, rec_fps / mcap_fps))
        mcap_fps, disk_fps, rec_fps, ratio = (
            statistics.median(r[k] for r in runs) for k in range(4)
        )
        print("write path at full speed:")
        print(
            f"  plain file write (disk)      {disk_fps:9.0f} frames/s "
            f"({disk_fps * size / 1e6:.0f} MB/s)"
        )
        print(
            f"  raw mcap Writer (the limit)  {mcap_fps:9.0f} frames/s "
            f"({mcap_fps * size / 1e6:.0f} MB/s)"
        )
        print(
            f"  recorder (3 cameras -> MCAP) {rec_fps:9.0f} frames/s "
            f"= {ratio:.2f} of the limit (median of {args.repeat} paired runs: "
            f"{', '.join(f'{r[3]:.2f}' for r in runs)}; goal >= 0.8); "
            f"{written} written, {drops} dropped; session start {startup_s * 1000:.0f} ms"
        )
        seconds = 10.0 if args.quick else 60.0
        nominal = _nominal(work, seconds)
        print(f"nominal load, 3 x 30 FPS for {nominal['seconds']:.0f} s:")
        print(f"  {nominal['fps']:.1f} frames/s written, {nominal['drops']} drops (goal 0)")
        print(
            f"  CPU {100 * nominal['cpu_core_fraction']:.1f} % of one core (goal < 5 %; "
            "the whole process, synthetic cameras included)"
        )
        print(
            f"  capture-to-disk latency median {nominal['latency_median_ms']:.0f} ms, "
            f"p99 {nominal['latency_p99_ms']:.0f} ms, max {nominal['latency_max_ms']:.0f} ms"
        )
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
