"""Upload throughput over loopback: the device uploader (tuspy) to a real server process,
1 GB in all, next to a plain local copy of the same bytes in the same run (the limit).

Prints MB/s of both, their ratio (goal >= 0.5) and the server's CPU seconds per MB.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import time
from pathlib import Path

import psutil

from device.uploader import upload_pending
from server.demo_support import mint_token, start_server
from shared.manifest import SegmentInfo, write_manifest
from shared.mcapio import SegmentWriter, file_sha256

FILES = 4
FILE_MB = 256
PAYLOAD = 1 << 20


def _make_session(pi: Path, template_dir: Path) -> Path:
    """A session whose segments are FILES real MCAP files of FILE_MB each (random payloads)."""
    from server.demo_support import make_session

    session_dir = make_session(pi, segments=1, frames=1, seed=99)
    (session_dir / "segment_0000.mcap").unlink()
    infos = []
    for i in range(FILES):
        path = session_dir / f"segment_{i:04d}.mcap"
        w = SegmentWriter(path)
        for k in range(FILE_MB):
            w.write_image("/sync/image", os.urandom(PAYLOAD), 1_765_620_000_000_000_000 + k, 0)
        w.close()
        infos.append(
            SegmentInfo(file=path.name, sha256=file_sha256(path), bytes=path.stat().st_size)
        )
    from shared.manifest import read_manifest

    manifest = read_manifest(session_dir)
    manifest.segments = infos
    write_manifest(session_dir, manifest)
    return session_dir


def _copy_seconds(files: list[Path], dst: Path, hash_too: bool = False) -> float:
    """The limit: read each file and write it elsewhere on the same disk, fsynced
    (optionally hashing it with SHA-256 on the way, as the server must)."""
    dst.mkdir()
    t0 = time.perf_counter()
    for f in files:
        sha = hashlib.sha256()
        with open(f, "rb") as fin, open(dst / f.name, "wb") as fout:
            while block := fin.read(8 << 20):
                fout.write(block)
                if hash_too:
                    sha.update(block)
            fout.flush()
            os.fsync(fout.fileno())
    return time.perf_counter() - t0


def _upload(work: Path, session_dir: Path, label: str, checksum: bool, total_mb: float) -> dict:
    root = work / f"server-{label}"
    token = mint_token(root, "device", "pi-test")
    srv = start_server(root, log_path=work / f"server-{label}.log")
    try:
        proc = psutil.Process(srv.process.pid)
        cpu0 = sum(proc.cpu_times()[:2])
        pi = work / f"pi-{label}"
        shutil.copytree(session_dir.parent, pi)  # fresh uploader state per run
        t0 = time.perf_counter()
        report = _upload_all(pi, srv.url, token, checksum)
        seconds = time.perf_counter() - t0
        cpu = sum(proc.cpu_times()[:2]) - cpu0
    finally:
        srv.stop()
    if report.errors:
        raise RuntimeError(f"upload failed: {report.errors}")
    return {"seconds": seconds, "mb_s": total_mb / seconds, "cpu_s_per_mb": cpu / total_mb}


def _upload_all(pi: Path, url: str, token: str, checksum: bool):
    if checksum:
        return upload_pending(pi, url, token)
    import device.uploader as up

    original = up.upload_file
    up.upload_file = lambda *a, **k: original(*a, **{**k, "checksum": False})
    try:
        return upload_pending(pi, url, token)
    finally:
        up.upload_file = original


def main() -> None:
    cores = os.cpu_count()
    print(f"{FILES} files x {FILE_MB} MiB of MCAP over loopback; {cores} CPU cores, shared")
    with tempfile.TemporaryDirectory(prefix="bench-upload-") as tmp:
        work = Path(tmp)
        session_dir = _make_session(work / "pi", work)
        files = sorted(session_dir.glob("segment_*.mcap"))
        total_mb = sum(f.stat().st_size for f in files) / 1e6
        copy_s = _copy_seconds(files, work / "copy")
        copy_mb_s = total_mb / copy_s
        print(f"limit: local copy (read + write + fsync)  {copy_mb_s:8.0f} MB/s  ({copy_s:.2f} s)")
        hashed_s = _copy_seconds(files, work / "copy-hashed", hash_too=True)
        print(f"for reference: copy + SHA-256            {total_mb / hashed_s:8.0f} MB/s  "
              f"(ratio to the limit {copy_s / hashed_s:.2f})")  # fmt: skip
        for label, checksum in (("sha1-per-chunk", True), ("no-chunk-checksum", False)):
            r = _upload(work, session_dir, label, checksum, total_mb)
            print(
                f"tus upload, {label:18}  {r['mb_s']:8.0f} MB/s  ({r['seconds']:.2f} s)  "
                f"ratio {r['mb_s'] / copy_mb_s:.2f}  "
                f"server CPU {1000 * r['cpu_s_per_mb']:.2f} ms/MB"
            )


if __name__ == "__main__":
    main()
