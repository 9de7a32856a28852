"""Upload throughput over loopback: the device uploader (tuspy) to a real server process,
1 GB in all, next to a plain local copy of the same bytes in the same run (the limit).

Prints MB/s of both, their ratio (goal >= 0.5) and the CPU time per MB of the server
process and of the client (this process: tuspy and requests), user and system apart.
"""

from __future__ import annotations

import hashlib
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

import psutil

from device.uploader import upload_pending
from shared.manifest import SegmentInfo, write_manifest
from shared.mcapio import SegmentWriter, file_sha256
from synth.live import mint_token, start_server

FILES = 4
FILE_MB = 256
PAYLOAD = 1 << 20


def _make_session(pi: Path, template_dir: Path) -> Path:
    """A session whose segments are FILES real MCAP files of FILE_MB each (random payloads)."""
    from synth.live import make_session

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


def _sha256_mb_s() -> float:
    block = os.urandom(64 << 20)
    sha, t0 = hashlib.sha256(), time.perf_counter()
    for _ in range(4):
        sha.update(block)
    return 4 * len(block) / 1e6 / (time.perf_counter() - t0)


def _upload(work: Path, session_dir: Path, label: str, checksum: bool, total_mb: float) -> dict:
    root = work / f"server-{label}"
    token = mint_token(root, "device", "pi-test")
    srv = start_server(root, log_path=work / f"server-{label}.log")
    try:
        proc = psutil.Process(srv.process.pid)
        pi = work / f"pi-{label}"
        shutil.copytree(session_dir.parent, pi)  # fresh uploader state per run
        server0, client0 = proc.cpu_times(), resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.perf_counter()
        report = upload_pending(pi, srv.url, token, checksum=checksum)
        seconds = time.perf_counter() - t0
        server1, client1 = proc.cpu_times(), resource.getrusage(resource.RUSAGE_SELF)
    finally:
        srv.stop()
    if report.errors:
        raise RuntimeError(f"upload failed: {report.errors}")
    ms_per_mb = 1000 / total_mb
    return {
        "seconds": seconds,
        "mb_s": total_mb / seconds,
        "server_user": (server1.user - server0.user) * ms_per_mb,
        "server_sys": (server1.system - server0.system) * ms_per_mb,
        "client_user": (client1.ru_utime - client0.ru_utime) * ms_per_mb,
        "client_sys": (client1.ru_stime - client0.ru_stime) * ms_per_mb,
    }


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
        print(f"for reference: SHA-256 alone, in memory   {_sha256_mb_s():8.0f} MB/s")
        for label, checksum in (("no chunk checksum", False), ("SHA-1 per chunk", True)):
            r = _upload(work, session_dir, label, checksum, total_mb)
            print(
                f"tus upload, {label:18}  {r['mb_s']:8.0f} MB/s  ({r['seconds']:.2f} s)  "
                f"ratio {r['mb_s'] / copy_mb_s:.2f}  CPU ms/MB: "
                f"server {r['server_user'] + r['server_sys']:.2f} "
                f"(user {r['server_user']:.2f}, sys {r['server_sys']:.2f}), "
                f"client {r['client_user'] + r['client_sys']:.2f} "
                f"(user {r['client_user']:.2f}, sys {r['client_sys']:.2f})"
            )


if __name__ == "__main__":
    main()
