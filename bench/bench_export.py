"""Export benchmark (issue 8): frames per second of each format on a synthetic processed
session, against the limit measured in the same run, and peak memory at two lengths.

    python -m bench.bench_export [--quick] [--lengths 60,120] [--workers N] [--runs ...]
                                 [--profile] [--root DIR]

The limit is the same frames of the same plan read and decoded + resized (the plan and
the tactile JPEGs read from the MCAP, as every export does first; then, in the same worker
processes, the GoPro frame through UMI's mask/crop/resize and both tactile JPEGs decoded
and resized), with nothing encoded or written. The session's files are read once before,
so that the limit finds them in the page cache as the exports do. Each figure is given per
second of wall time and per CPU second (this process and its workers: what the shared
machine's load moves least), the latter also against decode + resize alone; `--profile`
adds the CPU milliseconds per frame of each part, in this process with the workers'
settings. Peak memory is the largest sum of the resident sizes of the exporting process
and its workers, sampled every 20 ms; each length runs in a process of its own, so that its
peak is its own. `--root DIR` keeps the built sessions for a rerun.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import resource
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

from server.exports.frames import (
    ImageSettings,
    Sink,
    _decode_block,
    crop_resize,
    mask,
    plan_blocks,
    render_blocks,
    spool_tactile,
    tactile_image,
)
from server.exports.images import settings_of, tactile_names
from server.exports.plan import plan_export
from server.exports.registry import get_format
from server.exports.run import export_sessions
from server.exports.spec import ExportOptions
from synth.gopro_session import SessionSpec
from synth.processed_session import build_processed_session

GOPRO_SIZE = (960, 720)  # `--gopro-size 2704x2028`: what UMI's GoPro settings record


def session_spec(length_s: float, gopro_size: tuple[int, int] = GOPRO_SIZE) -> SessionSpec:
    """Sync phases of 8 s at both ends; 10 s episodes with 1 s pauses between them."""
    episodes, t = [], 10.0
    while t + 10.0 < length_s - 10.0:
        episodes.append((t, t + 10.0))
        t += 11.0
    return SessionSpec(
        seed=5, duration_s=length_s, phase_s=8.0, gopro_size=gopro_size, drift_ppm=30.0,
        episodes=tuple(episodes), chapter_frames=4000,
    )  # fmt: skip


class PeakRss:
    """Largest summed RSS of this process and its children while running."""

    def __init__(self) -> None:
        self.peak, self._stop = 0, threading.Event()
        self._me = psutil.Process()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            total = 0
            for p in [self._me, *self._me.children(recursive=True)]:
                with contextlib.suppress(psutil.Error):
                    total += p.memory_info().rss
            self.peak = max(self.peak, total)

    def __enter__(self) -> PeakRss:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def cpu_s() -> float:
    """CPU seconds of this process and its reaped children (the pools' workers) so far."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def limit_fps(session_dir: Path, options: ExportOptions, scratch: Path) -> dict:
    """Frames per second, and per CPU second, of reading and decoding + resizing the frames
    with nothing encoded or written: the plan, the tactile JPEGs read from the MCAP (which
    every export does first), then the same blocks in the same worker processes."""
    with PeakRss():  # as in run_format: its sampling costs the same CPU here
        c0, t0 = cpu_s(), time.perf_counter()
        plan = plan_export([session_dir], get_format("pretrain"), "all", options)
        spool = spool_tactile(plan, scratch)
        read = cpu_s() - c0
        blocks = [b for bs in plan_blocks(plan, spool, scratch, tactile_names(plan)) for b in bs]
        n = sum(o.count for o in render_blocks(blocks, settings_of(options), Sink("none"),
                                               options.workers))  # fmt: skip
        dt, dc = time.perf_counter() - t0, cpu_s() - c0
    return {"fps": n / dt, "cpu_fps": n / dc, "decode_cpu_fps": n / (dc - read),
            "read_ms": read / n * 1e3}  # fmt: skip


def _cpu_ms(fn, n: int) -> float:
    """Milliseconds of CPU (this process) per frame that `fn()` takes over n frames."""
    c0 = time.process_time()
    fn()
    return (time.process_time() - c0) / n * 1e3


def stage_costs(session_dir: Path, options: ExportOptions, scratch: Path) -> dict[str, float]:
    """Milliseconds of CPU per GoPro frame for each part of an export, on the plan's first
    block, in this process with the workers' settings (one thread, freed memory kept)."""
    import pickle

    import av
    import cv2
    import zarr

    from server.exports.frames import BlockOut
    from server.exports.heap import keep_freed_memory
    from server.exports.jpegxl import umi_compressor
    from server.exports.video import write_piece

    cv2.setNumThreads(1)
    t: dict[str, float] = {}
    c0 = time.process_time()
    plan = plan_export([session_dir], get_format("pretrain"), "all", options)
    spool = spool_tactile(plan, scratch)
    t["plan + tactile JPEGs read from the MCAP (whole plan)"] = (
        (time.process_time() - c0) / plan.frames * 1e3
    )
    block = plan_blocks(plan, spool, scratch, tactile_names(plan))[0][0]
    settings, n = settings_of(options), block.count
    plain = ImageSettings(settings.size, settings.tactile_size, mask_gripper=False)
    keep_freed_memory()  # the workers' settings (this process exists for the benchmark)
    full: list[np.ndarray] = []

    def decode() -> None:
        with av.open(block.chapter) as c:
            c.streams.video[0].codec_context.thread_count = 1
            for frame in c.decode(video=0):
                full.append(frame.to_ndarray(format="rgb24"))
                if len(full) == n:
                    break

    t["GoPro: PyAV decode + to_ndarray(rgb24), full size"] = _cpu_ms(decode, n)
    t["GoPro: UMI's mask, in place"] = _cpu_ms(lambda: [mask(i, settings) for i in full], n)
    raw: list[np.ndarray] = []
    t["GoPro: centre crop + INTER_AREA resize"] = _cpu_ms(
        lambda: raw.extend(crop_resize(i, settings.size) for i in full), n
    )
    full.clear()
    t["  (check: the worker's whole GoPro path, no mask)"] = _cpu_ms(
        lambda: list(_decode_block(block, plain)), n
    )
    fd = os.open(block.spool, os.O_RDONLY)
    refs = {r for refs in block.tactile.values() for r in refs}
    jpegs = [os.pread(fd, ln, off) for off, ln in refs]
    os.close(fd)
    tactile: list[np.ndarray] = []
    t["tactile: JPEG decode + resize (each distinct frame once)"] = _cpu_ms(
        lambda: tactile.extend(tactile_image(j, settings.tactile_size) for j in jpegs), n
    )
    codec = umi_compressor(options.compression_level, options.jpegxl_effort)
    gopro: list[bytes] = []
    t[f"JPEG XL: GoPro image (effort {options.jpegxl_effort})"] = _cpu_ms(
        lambda: gopro.extend(codec.encode(i) for i in raw), n
    )
    tac: list[bytes] = []
    t["JPEG XL: tactile images (each distinct frame once)"] = _cpu_ms(
        lambda: tac.extend(codec.encode(i) for i in tactile), n
    )
    out = BlockOut(block.number, n, gopro=gopro, tactile={"a": gopro, "b": gopro})

    def ipc() -> None:
        pickle.loads(pickle.dumps(out, protocol=pickle.HIGHEST_PROTOCOL))

    t["worker -> exporter: pickling a block's 3 x chunks"] = _cpu_ms(ipc, n)
    store = zarr.ZipStore(str(scratch / "chunks.zip"), mode="w")

    def put() -> None:
        for k in ("a", "b", "c"):
            for i, chunk in enumerate(gopro):
                store[f"data/{k}/{i}.0.0.0"] = chunk

    t["exporter: 3 chunks into the zip (ZipStore)"] = _cpu_ms(put, n)
    store.close()
    t["H.264: GoPro image (LeRobot, 1 thread)"] = _cpu_ms(
        lambda: write_piece(raw, scratch / "piece.mp4", settings.size, 60), n
    )
    return t


def run_format(session_dir: Path, fmt: str, out: Path, options: ExportOptions) -> dict:
    with PeakRss() as rss:
        c0, t0 = cpu_s(), time.perf_counter()
        result = export_sessions([session_dir], fmt, out, episodes="all", force=True,
                                 options=options)  # fmt: skip
        dt, dc = time.perf_counter() - t0, cpu_s() - c0
    frames = result.provenance.stats.frames
    return {"fps": frames / dt, "cpu_fps": frames / dc, "frames": frames,
            "mb": result.bytes / 1e6, "rss": rss.peak / 1e6}  # fmt: skip


def read_once(session_dir: Path) -> None:
    """Read every file of the session, so that the limit (measured first) finds them in the
    page cache as the exports after it do."""
    for p in session_dir.rglob("*"):
        if p.is_file():
            with open(p, "rb") as f:
                while f.read(1 << 22):
                    pass


def bench_session(session_dir: Path, scratch: Path, runs, base: ExportOptions, profile: bool):
    read_once(session_dir)
    limit = limit_fps(session_dir, base, scratch)
    print(f"  limit (read + decode + resize, nothing encoded or written): {limit['fps']:7.1f} "
          f"frames/s, {limit['cpu_fps']:6.1f} frames per CPU second (reading the plan and the "
          f"tactile JPEGs from the MCAP: {limit['read_ms']:.2f} ms of it per frame); load "
          f"average {os.getloadavg()[0]:.1f}")  # fmt: skip
    if profile:
        for part, ms in stage_costs(session_dir, base, scratch).items():
            print(f"    {part:<64} {ms:6.2f} ms per GoPro frame")
    for name, fmt, options in runs:
        target = scratch.parent / f"{fmt}-{session_dir.name}" / "dataset"
        r = run_format(session_dir, fmt, target, options)
        print(f"  {name:<22} {r['fps']:7.1f} frames/s = {r['fps'] / limit['fps']:4.2f} "
              f"of the limit; per CPU second {r['cpu_fps']:6.1f} = "
              f"{r['cpu_fps'] / limit['cpu_fps']:4.2f} "
              f"({r['cpu_fps'] / limit['decode_cpu_fps']:4.2f} of decode + resize alone); "
              f"{r['frames']} frames, {r['mb']:6.1f} MB, peak RSS "
              f"{r['rss']:6.0f} MB; load average {os.getloadavg()[0]:.1f}")  # fmt: skip
        shutil.rmtree(target.parent)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="45 s and 60 s sessions")
    ap.add_argument("--lengths", default="", help="session lengths in s, comma separated")
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--runs", default="umi,umi-e3,umi-none,pretrain,lerobot", help="which exports")
    ap.add_argument("--profile", action="store_true", help="ms per frame of each part")
    ap.add_argument("--root", default="", help="keep the sessions here, reuse them next time")
    ap.add_argument("--gopro-size", default="960x720", help="the GoPro clip's WxH")
    args = ap.parse_args(argv if argv is not None else [])
    gopro_size = tuple(int(v) for v in args.gopro_size.lower().split("x"))
    lengths = [float(x) for x in args.lengths.split(",") if x] or (
        [45.0, 60.0] if args.quick else [60.0, 120.0]
    )
    if len(lengths) > 1:  # each length in a process of its own: a peak RSS of its own
        import subprocess
        import sys

        rest = [a for a in (argv or []) if a != "--quick"]
        for length in lengths:
            subprocess.run([sys.executable, "-m", "bench.bench_export", *rest,
                            "--lengths", f"{length:g}"], check=True)  # fmt: skip
        return
    workers = args.workers or os.cpu_count() or 1
    base = ExportOptions(workers=workers)
    effort = base.jpegxl_effort
    known = {
        "umi": (f"umi (effort {effort})", "umi", base),
        "umi-e3": ("umi (effort 3)", "umi", base.model_copy(update={"jpegxl_effort": 3})),
        # what UMI's own script stores: imagecodecs' default effort
        "umi-none": ("umi (effort None)", "umi", base.model_copy(update={"jpegxl_effort": None})),
        "pretrain": (f"pretrain (effort {effort})", "pretrain", base),
        "lerobot": ("lerobot", "lerobot", base),
    }
    runs = [known[r] for r in args.runs.split(",")]
    print(f"GoPro {gopro_size[0]}x{gopro_size[1]} 59.94 fps, tactile 80x60 JPEG at 30 fps, "
          f"224x224 output, {workers} worker processes")  # fmt: skip
    tmp = Path(tempfile.mkdtemp(prefix="bench-export-"))
    keep = Path(args.root) if args.root else tmp
    try:
        for length in lengths:
            root = keep / f"root-{length:.0f}"
            t0 = time.perf_counter()
            sessions = sorted((root / "sessions").glob("*")) if args.root else []
            if sessions:
                session_dir = sessions[0]
                print(f"\n{length:.0f} s session: {session_dir}")
            else:
                session_dir = build_processed_session(
                    root, session_spec(length, gopro_size), invalid=()
                ).session_dir
                print(f"\n{length:.0f} s session: built in {time.perf_counter() - t0:.0f} s")
            scratch = tmp / f"scratch-{length:.0f}"
            scratch.mkdir()
            bench_session(session_dir, scratch, runs, base, args.profile)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
