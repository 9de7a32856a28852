"""The images of an export, streamed: each GoPro frame decoded once, in worker processes.

An episode's frames are cut into blocks of consecutive frames within one chapter. A worker
seeks to its block, decodes it (plus the few frames from the keyframe before it), turns
each frame into the dataset's image (UMI's gripper mask, centre crop, INTER_AREA resize),
decodes and resizes the tactile frames matched to it (their JPEGs are copied beforehand
from the MCAP into a spool file under the export's scratch folder), and hands the result
to a sink: JPEG XL chunks for the zarr formats, MP4 pieces for LeRobot, nothing for the
benchmark's limit. At most two blocks per worker are in flight, so memory does not grow
with the session.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import simplejpeg

from server.exports.errors import ExportError
from server.exports.heap import keep_freed_memory
from server.exports.inpaint import BlockTags, block_tags, inpaint_frame
from server.exports.plan import TACTILE, ExportEpisode, ExportPlan
from server.pipeline.episodes import stream_times
from shared.mcapio import ScanResult as _Scan
from shared.mcapio import iter_records, session_segments
from shared.topics import STREAM_TOPICS

BLOCK_FRAMES = 240
UMI_HEIGHT = 2028  # UMI's mask polygons are drawn in 2.7K pixels (2704 x 2028)
_GRIPPER = ((1352, 1730), (1100, 1700), (650, 1500), (0, 1350), (0, 2028), (1352, 2704))
_MIRROR = ((540, 1700), (680, 1450), (590, 1070), (290, 1130), (290, 1770), (550, 1770))


def _canonical(points) -> np.ndarray:
    """UMI's canonical coordinates (origin at the centre, unit = image height) of a left
    polygon in 2.7K (x, y) pixels, and its mirror image on the right."""
    left = (np.asarray(points, np.float64) - np.array([2704, 2028]) / 2) / UMI_HEIGHT
    right = left * np.array([-1.0, 1.0])
    return np.stack([left, right])


GRIPPER_POLYGONS = _canonical(_GRIPPER)
MIRROR_POLYGONS = _canonical(_MIRROR)


@dataclass(frozen=True)
class ImageSettings:
    size: tuple[int, int]
    tactile_size: tuple[int, int]
    mask_gripper: bool = True
    mask_mirror: bool = False
    inpaint_tags: bool = True  # UMI's tag inpainting (server/exports/inpaint.py)


@dataclass(frozen=True)
class Sink:
    kind: str  # "jpegxl" | "mp4" | "none"
    level: int = 99
    effort: int | None = None
    directory: str = ""  # mp4: where the pieces go
    fps: int = 60


@dataclass(frozen=True)
class Block:
    number: int
    chapter: str
    start_s: float  # local video time of the first frame
    count: int
    fps: float
    spool: str
    tactile: dict[str, tuple[tuple[int, int], ...]]  # finger -> (offset, length) per frame
    tags: BlockTags | None = None  # the ArUco tags detected in its frames, to inpaint


@dataclass
class BlockOut:
    number: int
    count: int
    gopro: list[bytes] = field(default_factory=list)  # jpegxl chunks
    tactile: dict[str, list[bytes]] = field(default_factory=dict)
    pieces: dict[str, str] = field(default_factory=dict)  # mp4: camera -> file
    checksum: int = 0  # none: a sum over the images, so the work cannot be skipped
    # mp4: per camera, per channel (sum, sum of squares, min, max) of pixels in [0, 1], over
    # every 4th row and column
    pixel_stats: dict[str, np.ndarray] = field(default_factory=dict)


def mask(img: np.ndarray, settings: ImageSettings) -> np.ndarray:
    """UMI's predefined mask (gripper, optionally mirrors), filled black in place."""
    polygons = []
    if settings.mask_mirror:
        polygons.extend(MIRROR_POLYGONS)
    if settings.mask_gripper:
        polygons.extend(GRIPPER_POLYGONS)
    h, w = img.shape[:2]
    for coords in polygons:
        pts = np.round(coords * h + np.array([w, h]) / 2).astype(np.int32)
        cv2.fillPoly(img, [pts], color=(0, 0, 0), lineType=cv2.LINE_8)
    return img


def crop_resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """UMI's image transform: the centre crop of the output's aspect ratio, INTER_AREA."""
    ih, iw = img.shape[:2]
    ow, oh = size
    cw = round(ih / oh * ow)
    x0, y0 = (iw - cw) // 2, 0
    return cv2.resize(img[y0 : y0 + ih, x0 : x0 + cw], size, interpolation=cv2.INTER_AREA)


def gopro_image(
    frame: av.VideoFrame, settings: ImageSettings, tags: BlockTags | None = None, row: int = 0
) -> np.ndarray:
    img = inpaint_frame(frame.to_ndarray(format="rgb24"), tags, row, settings.inpaint_tags)
    return crop_resize(mask(img, settings), settings.size)


def tactile_image(jpeg: bytes, size: tuple[int, int]) -> np.ndarray:
    img = simplejpeg.decode_jpeg(jpeg, colorspace="RGB")
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


# --- tactile spool ----------------------------------------------------------------------


def spool_tactile(plan: ExportPlan, directory: Path) -> dict[tuple[str, str], dict[int, tuple]]:
    """Copy the tactile JPEGs the plan uses into one spool file per session.

    Returns (session id, finger) -> {index in time order: (offset, length)}. One pass over
    the MCAP when each stream's frames are stored in time order (the recorder's way);
    otherwise a first pass reads the times, to place each frame in time order.
    """
    out: dict[tuple[str, str], dict[int, tuple]] = {}
    for s in plan.sessions:
        wanted = {n: set() for n in TACTILE}
        for e in plan.episodes:
            if e.session is s:
                for n, idx in e.tactile_index.items():
                    wanted[n].update(int(i) for i in idx)
        names = [n for n in TACTILE if wanted[n]]
        if not names:
            continue
        path = directory / f"{s.session_id}.tactile"
        offsets = spool_frames(s.session_dir / "raw", path, {n: wanted[n] for n in names})
        for n in names:
            missing = wanted[n] - offsets[n].keys()
            if missing:
                raise ExportError(f"session {s.session_id}: {len(missing)} {n} frames unreadable")
            out[(s.session_id, n)] = offsets[n]
    return out


def spool_frames(raw: Path, path: Path, wanted: dict[str, set[int]]) -> dict[str, dict[int, tuple]]:
    """The `wanted` frames (stream name -> indexes in time order) of a session's MCAP into
    the file `path`; returns stream name -> {index: (offset, length)}."""
    try:
        return _spool(raw, path, wanted, None)
    except _Unsorted:
        return _spool(raw, path, wanted, stream_times(raw, {n: STREAM_TOPICS[n] for n in wanted}))


class _Unsorted(Exception):
    pass


def _spool(
    raw: Path, path: Path, wanted: dict[str, set[int]], times: dict[str, np.ndarray] | None
) -> dict[str, dict[int, tuple]]:
    """A frame's index is its place in time order: from `times`, or (None) its place in
    the file, while the file is in time order (_Unsorted when it is not)."""
    names = list(wanted)
    offsets = {n: {} for n in names}
    seen = {n: {} for n in names}  # log time -> occurrences, for equal times
    count = dict.fromkeys(names, 0)
    last = dict.fromkeys(names, -1)
    by_topic = {STREAM_TOPICS[n]: n for n in names}
    with open(path, "wb") as f:
        for seg in session_segments(raw):
            scan = _Scan()
            for msg in iter_records(seg, scan):
                channel = scan.channels.get(msg.channel_id)
                name = by_topic.get(channel.topic) if channel is not None else None
                if name is None:
                    continue
                if times is None:
                    if msg.log_time < last[name]:
                        raise _Unsorted
                    last[name], k = msg.log_time, count[name]
                    count[name] += 1
                else:
                    k = int(np.searchsorted(times[name], msg.log_time, "left"))
                    k += seen[name].get(msg.log_time, 0)
                    seen[name][msg.log_time] = seen[name].get(msg.log_time, 0) + 1
                if k in wanted[name]:
                    jpeg = _jpeg_of(msg.data)
                    offsets[name][k] = (f.tell(), len(jpeg))
                    f.write(jpeg)
    return offsets


def _jpeg_of(data: bytes) -> bytes:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    return CompressedImage.FromString(data).data


# --- blocks -----------------------------------------------------------------------------


def episode_blocks(
    e: ExportEpisode, spool: dict, directory: Path, first_number: int, fingers: list[str]
) -> list[Block]:
    """The blocks of one episode, split at chapter ends and every BLOCK_FRAMES frames."""
    s = e.session
    bases = np.cumsum([0] + [c.frames for c in s.chapters])
    blocks, i = [], 0
    while i < len(e):
        ci = int(np.searchsorted(bases, e.frames[i], "right")) - 1
        if ci >= len(s.chapters):
            raise ExportError(f"session {s.session_id}: frame {e.frames[i]} beyond the video")
        stop = min(len(e), i + BLOCK_FRAMES, i + int(bases[ci + 1] - e.frames[i]))
        skip = np.flatnonzero(np.diff(e.frames[i:stop]) != 1)  # bimanual camera1: a frame
        stop = i + int(skip[0]) + 1 if len(skip) else stop  # repeated or skipped by the match
        ch = s.chapters[ci]
        tactile = {
            n: tuple(spool[(s.session_id, n)][int(k)] for k in idx[i:stop])
            for n, idx in e.tactile_index.items()
            if n in fingers
        }
        blocks.append(
            Block(
                number=first_number + len(blocks),
                chapter=str(ch.path),
                start_s=float(e.t_s[i] - ch.start_s),
                count=stop - i,
                fps=ch.fps,
                spool=str(directory / f"{s.session_id}.tactile"),
                tactile=tactile,
                tags=block_tags(s.tags, e.frames[i:stop]),
            )
        )
        i = stop
    return blocks


def plan_blocks(
    plan: ExportPlan, spool: dict, directory: Path, fingers: list[str]
) -> list[list[Block]]:
    """Blocks per exported episode, numbered in dataset order, with the given fingers."""
    out, n = [], 0
    for e in plan.episodes:
        blocks = episode_blocks(e, spool, directory, n, fingers)
        n += len(blocks)
        out.append(blocks)
    return out


def _decode_block(block: Block, settings: ImageSettings) -> Iterator[np.ndarray]:
    half = 0.5 / block.fps
    got = 0
    with av.open(block.chapter) as container:
        stream = container.streams.video[0]
        stream.codec_context.thread_count = 1
        tb = stream.time_base or Fraction(1, 1)
        first = stream.start_time or 0
        container.seek(first + int(max(0.0, block.start_s - half) / tb), stream=stream)
        for frame in container.decode(stream):
            t = float((frame.pts - first) * tb) if frame.pts is not None else 0.0
            if t < block.start_s - half:
                continue
            if got == 0 and t > block.start_s + half:
                break
            yield gopro_image(frame, settings, block.tags, got)
            got += 1
            if got == block.count:
                return
    raise ExportError(f"{Path(block.chapter).name}: {got} of {block.count} frames decoded")


def _tactile_images(block: Block, settings: ImageSettings) -> dict[str, list[np.ndarray]]:
    if not block.tactile:
        return {}
    fd = os.open(block.spool, os.O_RDONLY)
    try:
        out = {}
        for n, refs in block.tactile.items():
            # the tactile cameras run slower than the GoPro: a frame repeats; decode it once
            images = {
                ref: tactile_image(os.pread(fd, ref[1], ref[0]), settings.tactile_size)
                for ref in dict.fromkeys(refs)
            }
            out[n] = [images[ref] for ref in refs]
        return out
    finally:
        os.close(fd)


def render_block(block: Block, settings: ImageSettings, sink: Sink) -> BlockOut:
    """Worker entry point: the block's images, through the sink."""
    cv2.setNumThreads(1)
    out = BlockOut(block.number, block.count)
    tactile = _tactile_images(block, settings)
    if sink.kind == "jpegxl":
        from server.exports.jpegxl import umi_compressor

        codec = umi_compressor(sink.level, sink.effort)
        out.gopro = [codec.encode(img) for img in _decode_block(block, settings)]
        out.tactile = {n: _encode_once(codec, imgs) for n, imgs in tactile.items()}
    elif sink.kind == "mp4":
        from server.exports.video import write_piece

        base = Path(sink.directory) / f"{block.number:06d}"
        cameras = {"gopro": (_decode_block(block, settings), settings.size)}
        cameras.update({n: (imgs, settings.tactile_size) for n, imgs in tactile.items()})
        for name, (images, size) in cameras.items():
            acc = np.zeros((4, 3))
            acc[2], acc[3] = np.inf, -np.inf
            path = Path(f"{base}.{name}.mp4")
            out.pieces[name] = write_piece(_accumulate(images, acc), path, size, sink.fps)
            out.pixel_stats[name] = acc
    else:
        out.checksum = sum(int(img[::16, ::16].sum()) for img in _decode_block(block, settings))
        out.checksum += sum(int(i[::16, ::16].sum()) for imgs in tactile.values() for i in imgs)
    return out


def _encode_once(codec, images: list[np.ndarray]) -> list[bytes]:
    """Encoded images; a repeated image (the same array) is encoded once."""
    done: dict[int, bytes] = {}
    for img in images:
        if id(img) not in done:
            done[id(img)] = codec.encode(img)
    return [done[id(img)] for img in images]


def _accumulate(images: Iterator[np.ndarray], acc: np.ndarray) -> Iterator[np.ndarray]:
    for img in images:
        x = img[::4, ::4].reshape(-1, 3).astype(np.float64) / 255.0  # every 16th pixel
        acc[0] += x.sum(0)
        acc[1] += (x * x).sum(0)
        acc[2] = np.minimum(acc[2], x.min(0))
        acc[3] = np.maximum(acc[3], x.max(0))
        yield img


def render_blocks(
    blocks: list[Block], settings: ImageSettings, sink: Sink, workers: int
) -> Iterator[BlockOut]:
    """The blocks' outputs in order, from `workers` processes (0: one per CPU)."""
    workers = workers or os.cpu_count() or 1
    if workers == 1:  # in this process, with glibc's malloc defaults (server/exports/heap.py)
        for b in blocks:
            yield render_block(b, settings, sink)
        return
    import multiprocessing

    pool = ProcessPoolExecutor(
        workers, mp_context=multiprocessing.get_context("spawn"), initializer=keep_freed_memory
    )
    pending: deque = deque()
    todo = iter(blocks)
    try:
        for b in todo:
            pending.append(pool.submit(render_block, b, settings, sink))
            if len(pending) >= 2 * workers:
                break
        while pending:
            result = pending.popleft().result()
            nxt = next(todo, None)
            if nxt is not None:
                pending.append(pool.submit(render_block, nxt, settings, sink))
            yield result
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
