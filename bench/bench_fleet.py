"""Many devices at once: two, then eight, device uploaders sending their sessions to one
server at the same time, while the server processes a GoPro session (its `process` job
runs through the uploads).

Checks: every file accepted with the SHA-256 the device computed, no upload error, no
exception in the server's log (a 5xx). Prints per round the wall time, MB/s in all, the
server's CPU (main process and its job workers, user + system, as % of one core) and its
peak memory (RSS of the main process, and with the workers), next to the plain local copy
speed of the same bytes in the same run (the limit of the disk).

    python -m bench fleet
"""

from __future__ import annotations

import hashlib
import shutil
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import psutil

from device.uploader import upload_pending
from server.config import ServerSettings
from server.importer import import_session
from shared.manifest import read_manifest
from synth.gopro_session import SessionSpec, generate_session
from synth.live import make_session, mint_token, start_server

ROUNDS = (2, 8)
SEGMENTS, FRAMES = 3, 20  # per device session: 3 segments x 20 frames x 2 streams, 640x480


class Sampler(threading.Thread):
    """CPU seconds and peak RSS of a process and its children, sampled every 0.2 s."""

    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.proc = psutil.Process(pid)
        self.stop = threading.Event()
        self.peak_main = self.peak_all = 0
        self.cpu: dict[int, float] = {}

    def _sample(self) -> None:
        procs = [self.proc, *self.proc.children(recursive=True)]
        total = 0
        for p in procs:
            try:
                with p.oneshot():
                    rss, t = p.memory_info().rss, p.cpu_times()
            except psutil.Error:
                continue
            self.cpu[p.pid] = t.user + t.system
            total += rss
            if p.pid == self.proc.pid:
                self.peak_main = max(self.peak_main, rss)
        self.peak_all = max(self.peak_all, total)

    def run(self) -> None:
        while not self.stop.wait(0.2):
            self._sample()

    def cpu_s(self) -> tuple[float, float]:
        """CPU seconds so far: (main process, job workers)."""
        self._sample()
        main = self.cpu.get(self.proc.pid, 0.0)
        return main, sum(self.cpu.values()) - main


def _processing_session(tmp: Path) -> tuple[Path, list[Path]]:
    spec = SessionSpec(seed=7, duration_s=30.0, phase_s=8.0, episodes=((10.0, 20.0),))
    session = generate_session(tmp / "synthetic", spec)
    raw = session.session_dir / "raw"
    return raw, sorted((raw / "gopro").glob("*.MP4"))


def _processing_running(c: httpx.Client, root: Path, session_id: str) -> None:
    """Return once a process job of the session runs: the one queued after its ingest, or,
    when that one has ended, a new one from scratch (its stamps removed: every stage runs)."""
    deadline = time.monotonic() + 600
    while (state := _job_state(c, session_id)) != "running":
        if state in ("done", "failed"):
            (root / "sessions" / session_id / "derived" / ".stamps.json").unlink(missing_ok=True)
            c.post(f"/api/v1/sessions/{session_id}/jobs", json={"kind": "process"})
        if time.monotonic() > deadline:
            raise TimeoutError(f"no process job of {session_id} ran within 600 s ({state})")
        time.sleep(0.2)


def _job_state(c: httpx.Client, session_id: str) -> str | None:
    jobs = [j for j in c.get(f"/api/v1/sessions/{session_id}").json()["jobs"]]
    process = [j for j in jobs if j["kind"] == "process"]
    return process[-1]["state"] if process else None


def _upload_round(url: str, tokens: dict[str, str], pis: dict[str, Path]) -> list[str]:
    def one(device: str) -> list[str]:
        return upload_pending(pis[device], url, tokens[device]).errors

    with ThreadPoolExecutor(len(pis)) as pool:
        return [e for errors in pool.map(one, pis) for e in errors]


def _check_accepted(c: httpx.Client, pis: dict[str, Path]) -> list[str]:
    wrong = []
    for pi in pis.values():
        for session_dir in (d for d in pi.iterdir() if d.is_dir()):
            manifest = read_manifest(session_dir)
            files = {
                f["name"]: f for f in c.get(f"/api/v1/sessions/{session_dir.name}").json()["files"]
            }
            for seg in manifest.segments:
                local = hashlib.sha256((session_dir / seg.file).read_bytes()).hexdigest()
                f = files.get(seg.file, {})
                if f.get("state") != "accepted" or f.get("sha256") != local:
                    wrong.append(f"{session_dir.name}/{seg.file}: {f.get('state')}")
    return wrong


def _copy_speed(pis: dict[str, Path], dest: Path) -> float:
    files = [p for pi in pis.values() for p in pi.rglob("*.mcap")]
    t0 = time.perf_counter()
    for i, p in enumerate(files):
        shutil.copyfile(p, dest / f"{i}.mcap")
    elapsed = time.perf_counter() - t0
    return sum(p.stat().st_size for p in files) / elapsed / 1e6


def main() -> None:
    with tempfile.TemporaryDirectory(prefix="vitamin-fleet-") as tmp_name:
        tmp = Path(tmp_name)
        root = tmp / "server"
        user = mint_token(root, "user", "bench")
        raw, chapters = _processing_session(tmp)
        imported = import_session(ServerSettings(data=root), raw, chapters)
        pis_of, tokens = {}, {}
        for n in ROUNDS:
            devices = [f"pi-{n}x{i:02d}" for i in range(n)]
            tokens |= {d: mint_token(root, "device", d) for d in devices}
            pis_of[n] = {d: tmp / f"round{n}" / d for d in devices}
            for i, d in enumerate(devices):
                make_session(pis_of[n][d], device_id=d, segments=SEGMENTS, frames=FRAMES,
                             seed=i, frame_size=(640, 480))  # fmt: skip
        srv = start_server(root, log_path=tmp / "server.log")
        try:
            sampler = Sampler(srv.process.pid)
            sampler.start()
            c = httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {user}"})
            for n in ROUNDS:
                pis = pis_of[n]
                _processing_running(c, root, imported.session_id)
                mb = sum(p.stat().st_size for pi in pis.values() for p in pi.rglob("*.mcap")) / 1e6
                (main0, jobs0), t0 = sampler.cpu_s(), time.perf_counter()
                sampler.peak_main = sampler.peak_all = 0
                errors = _upload_round(srv.url, tokens, pis)
                wall = time.perf_counter() - t0
                main1, jobs1 = sampler.cpu_s()
                state_after = _job_state(c, imported.session_id)
                wrong = _check_accepted(c, pis)
                copy_dir = tmp / f"copy{n}"
                copy_dir.mkdir()
                limit = _copy_speed(pis, copy_dir)
                print(
                    f"{n} devices: {mb:.0f} MB in {wall:.1f} s = {mb / wall:.1f} MB/s "
                    f"(local copy {limit:.0f} MB/s); upload errors {len(errors)}, files not "
                    f"accepted or wrong SHA-256 {len(wrong)}; server CPU: main process "
                    f"{100 * (main1 - main0) / wall:.0f} % of one core, job workers "
                    f"{100 * (jobs1 - jobs0) / wall:.0f} %; peak RSS "
                    f"{sampler.peak_main / 2**20:.0f} MiB main, "
                    f"{sampler.peak_all / 2**20:.0f} MiB with workers; the process job, "
                    f"running at the start, is {state_after} at the end",
                    flush=True,
                )
                for line in (errors + wrong)[:5]:
                    print("  " + line)
            log = (tmp / "server.log").read_text(errors="replace")
            print(f"server log: {log.count('Traceback')} tracebacks (a 5xx leaves one)")
            sampler.stop.set()
        finally:
            srv.stop()


if __name__ == "__main__":
    main()
