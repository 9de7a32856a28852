"""Export benchmark (issue 8): frames per second of each format on a synthetic processed
session, against the limit measured in the same run, and peak memory at two lengths.

    python -m bench.bench_export [--quick] [--lengths 60,120] [--workers N] [--runs ...]

The limit is the same frames of the same plan decoded and resized (GoPro frame through
UMI's mask/crop/resize, both tactile JPEGs decoded and resized) in the same worker
processes, with nothing encoded or written. Each figure is given per second of wall time
and per CPU second (this process and its workers: what the shared machine's load does
not move); `--profile` adds the milliseconds of one core per frame of each part. Peak
memory is the largest sum of the resident sizes of the exporting process and its workers,
sampled every 20 ms.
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

GOPRO_SIZE = (960, 720)


def session_spec(length_s: float) -> SessionSpec:
    """Sync phases of 8 s at both ends; 10 s episodes with 1 s pauses between them."""
    episodes, t = [], 10.0
    while t + 10.0 < length_s - 10.0:
        episodes.append((t, t + 10.0))
        t += 11.0
    return SessionSpec(
        seed=5, duration_s=length_s, phase_s=8.0, gopro_size=GOPRO_SIZE, drift_ppm=30.0,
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
    """Frames per second, and per CPU second, of decode + resize with nothing written."""
    plan = plan_export([session_dir], get_format("pretrain"), "all", options)
    spool = spool_tactile(plan, scratch)
    blocks = [b for bs in plan_blocks(plan, spool, scratch, tactile_names(plan)) for b in bs]
    with PeakRss():  # as in run_format: its sampling costs the same CPU here
        c0, t0 = cpu_s(), time.perf_counter()
        n = sum(o.count for o in render_blocks(blocks, settings_of(options), Sink("none"),
                                               options.workers))  # fmt: skip
        dt, dc = time.perf_counter() - t0, cpu_s() - c0
    return {"fps": n / dt, "cpu_fps": n / dc}


def stage_costs(session_dir: Path, options: ExportOptions, scratch: Path) -> dict[str, float]:
    """Milliseconds of one core per GoPro frame for each part of a worker's work, on the
    plan's first block, in this process (where the time goes)."""
    import av
    import cv2

    from server.exports.jpegxl import umi_compressor
    from server.exports.video import write_piece

    cv2.setNumThreads(1)
    plan = plan_export([session_dir], get_format("pretrain"), "all", options)
    spool = spool_tactile(plan, scratch)
    block = plan_blocks(plan, spool, scratch, tactile_names(plan))[0][0]
    settings = settings_of(options)
    n = block.count
    t = {}
    t0 = time.perf_counter()
    plain = ImageSettings(settings.size, settings.tactile_size, mask_gripper=False)
    raw = list(_decode_block(block, plain))
    t["GoPro decode + crop + resize, no mask"] = time.perf_counter() - t0
    with av.open(block.chapter) as c:
        frame = next(c.decode(video=0))
    t0 = time.perf_counter()
    for _ in range(n):
        img = frame.to_ndarray(format="rgb24")
    t["  of which to_ndarray(rgb24) at full size"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(n):
        crop_resize(mask(img.copy(), settings), settings.size)
    t["GoPro mask + crop + resize (incl. a copy)"] = time.perf_counter() - t0
    fd = os.open(block.spool, os.O_RDONLY)
    refs = {r for refs in block.tactile.values() for r in refs}
    jpegs = [os.pread(fd, ln, off) for off, ln in refs]
    os.close(fd)
    t0 = time.perf_counter()
    tactile = [tactile_image(j, settings.tactile_size) for j in jpegs]
    t["tactile decode + resize (distinct frames)"] = time.perf_counter() - t0
    codec = umi_compressor(options.compression_level, options.jpegxl_effort)
    t0 = time.perf_counter()
    for img in raw:
        codec.encode(img)
    t[f"JPEG XL GoPro (effort {options.jpegxl_effort})"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for img in tactile:
        codec.encode(img)
    t[f"JPEG XL tactile, distinct frames (effort {options.jpegxl_effort})"] = (
        time.perf_counter() - t0
    )
    t0 = time.perf_counter()
    write_piece(raw, scratch / "piece.mp4", settings.size, 60)
    t["H.264 GoPro (LeRobot)"] = time.perf_counter() - t0
    return {k: v / n * 1e3 for k, v in t.items()}


def run_format(session_dir: Path, fmt: str, out: Path, options: ExportOptions) -> dict:
    with PeakRss() as rss:
        c0, t0 = cpu_s(), time.perf_counter()
        result = export_sessions([session_dir], fmt, out, episodes="all", force=True,
                                 options=options)  # fmt: skip
        dt, dc = time.perf_counter() - t0, cpu_s() - c0
    frames = result.provenance.stats.frames
    return {"fps": frames / dt, "cpu_fps": frames / dc, "frames": frames,
            "mb": result.bytes / 1e6, "rss": rss.peak / 1e6}  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="30 s and 60 s sessions")
    ap.add_argument("--lengths", default="", help="session lengths in s, comma separated")
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--runs", default="umi,umi-e7,pretrain,lerobot", help="which exports")
    ap.add_argument("--profile", action="store_true", help="ms per frame of each part")
    args = ap.parse_args(argv if argv is not None else [])
    lengths = [float(x) for x in args.lengths.split(",") if x] or (
        [30.0, 60.0] if args.quick else [60.0, 120.0]
    )
    workers = args.workers or os.cpu_count() or 1
    base = ExportOptions(workers=workers)
    e7 = base.model_copy(update={"jpegxl_effort": None})  # libjxl's default, UMI's script's
    known = {"umi": ("umi", base), "umi-e7": ("umi", e7), "pretrain": ("pretrain", base),
             "lerobot": ("lerobot", base)}  # fmt: skip
    runs = [known[r] for r in args.runs.split(",")]
    print(f"GoPro {GOPRO_SIZE[0]}x{GOPRO_SIZE[1]} 59.94 fps, tactile 80x60 JPEG at 30 fps, "
          f"224x224 output, {workers} worker processes")  # fmt: skip
    tmp = Path(tempfile.mkdtemp(prefix="bench-export-"))
    try:
        for length in lengths:
            root = tmp / f"root-{length:.0f}"
            t0 = time.perf_counter()
            session = build_processed_session(root, session_spec(length), invalid=())
            print(f"\n{length:.0f} s session: built in {time.perf_counter() - t0:.0f} s")
            scratch = tmp / f"scratch-{length:.0f}"
            scratch.mkdir()
            limit = limit_fps(session.session_dir, base, scratch)
            print(f"  limit (decode + resize, nothing written): {limit['fps']:7.1f} frames/s, "
                  f"{limit['cpu_fps']:6.1f} frames per CPU second; load average "
                  f"{os.getloadavg()[0]:.1f}")  # fmt: skip
            if args.profile:
                for part, ms in stage_costs(session.session_dir, base, scratch).items():
                    print(f"    {part:<48} {ms:6.2f} ms per GoPro frame")
            for fmt, options in runs:
                label = fmt if fmt == "lerobot" else f"{fmt} (effort {options.jpegxl_effort or 7})"
                target = tmp / f"{fmt}-{length:.0f}" / "dataset"
                r = run_format(session.session_dir, fmt, target, options)
                print(f"  {label:<17} {r['fps']:7.1f} frames/s = {r['fps'] / limit['fps']:4.2f} "
                      f"of the limit; per CPU second {r['cpu_fps']:6.1f} = "
                      f"{r['cpu_fps'] / limit['cpu_fps']:4.2f}; {r['frames']} frames, "
                      f"{r['mb']:6.1f} MB, peak RSS {r['rss']:6.0f} MB; load average "
                      f"{os.getloadavg()[0]:.1f}")  # fmt: skip
                shutil.rmtree(target.parent)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
