"""Job throughput: the embedded executor (a 2-process pool) against the Ray executor with 1,
2 and 4 local Ray workers (`ray.init(num_cpus=n)`), on this machine's cores.

Each round queues the ingest jobs of the same synthetic sessions (real MCAP segments of
JPEG frames: read, checked, indexed, thumbnails written) in a fresh data root and times them
from the executor's first claim to the last job's end: sessions per hour. Then 30 no-op jobs:
the wall time per job is the executor's scheduling overhead (claim, submit, lease, finish in
the catalog). Printed beside the limits measured in the same run: one ingest run in this
process (the work itself; cores x 3600 / t is the most sessions per hour these cores give),
and a bare Ray task round trip.

    python -m bench scale
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

from sqlalchemy import update

from server.catalog import Catalog, Job, JobState
from server.config import ServerSettings
from server.importer import import_session
from server.job_kinds import JOB_KINDS
from server.jobs import EmbeddedExecutor, enqueue
from server.pipeline.ingest import index_session
from server.storage import DataRoot
from synth.live import make_session

SESSIONS, SEGMENTS, FRAMES, SIZE = 12, 2, 45, (320, 240)
NOOPS = 30
WARM_UP = 4  # no-op jobs that bring every worker up before a timed round
HELD = "held"  # a state no executor claims
RAY_WORKERS = (1, 2, 4)
REPO = Path(__file__).resolve().parents[1]
KINDS = {"ingest": JOB_KINDS["ingest"], "noop": "bench.bench_scale:noop"}


def noop(ctx) -> str:
    return "nothing"


def _wait_all(catalog: Catalog, timeout_s: float = 900.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with catalog.session() as s:
            open_jobs = s.query(Job).filter(Job.state.in_([JobState.QUEUED, JobState.RUNNING]))
            if open_jobs.count() == 0:
                failed = s.query(Job).filter(Job.state == JobState.FAILED).count()
                if failed:
                    raise RuntimeError(f"{failed} jobs failed")
                return
        time.sleep(0.05)
    raise TimeoutError("jobs did not finish")


def _set_state(catalog: Catalog, old: str, new: str) -> None:
    with catalog.session() as s:
        s.execute(update(Job).where(Job.state == old).values(state=new))


def _round(make_executor, sessions: list[Path], tmp: Path, name: str) -> tuple[float, float]:
    """(sessions per hour, seconds per no-op job) for one executor."""
    root = tmp / f"root-{name}"
    settings = ServerSettings(data=root)
    for s in sessions:
        import_session(settings, s, [])  # queues its ingest job
    catalog = Catalog(settings.resolved_database_url())
    # Hold the ingest jobs while the executor starts its workers (a pool, Ray's processes),
    # so the round times the jobs, not the start-up.
    _set_state(catalog, JobState.QUEUED, HELD)
    executor = make_executor(catalog, DataRoot(root).init())
    executor.start()
    with catalog.session() as s:
        for i in range(WARM_UP):
            enqueue(s, "noop", f"warm-{i}")
    executor.wake()
    _wait_all(catalog)
    t0 = time.perf_counter()
    _set_state(catalog, HELD, JobState.QUEUED)
    executor.wake()
    _wait_all(catalog)
    ingest_s = time.perf_counter() - t0
    with catalog.session() as s:
        for i in range(NOOPS):
            enqueue(s, "noop", f"noop-{i}")
    t0 = time.perf_counter()
    executor.wake()
    _wait_all(catalog)
    noop_s = (time.perf_counter() - t0) / NOOPS
    executor.stop()
    catalog.dispose()
    return len(sessions) * 3600 / ingest_s, noop_s


def _ray_round_trip(n: int = 200) -> float:
    import ray

    @ray.remote
    def nothing() -> None:
        return None

    ray.get([nothing.remote() for _ in range(20)])  # workers up
    t0 = time.perf_counter()
    ray.get([nothing.remote() for _ in range(n)])
    return (time.perf_counter() - t0) / n


def main() -> None:
    cores = os.cpu_count() or 1
    tmp = Path(tempfile.mkdtemp(prefix="vitamin-bench-scale-"))
    try:
        pi = tmp / "pi"
        sessions = [
            make_session(pi, segments=SEGMENTS, frames=FRAMES, seed=i, frame_size=SIZE)
            for i in range(SESSIONS)
        ]
        mb = sum(f.stat().st_size for s in sessions for f in s.iterdir()) / 1e6 / SESSIONS
        t0 = time.perf_counter()
        index_session(sessions[0], tmp / "derived-limit")
        work_s = time.perf_counter() - t0
        print(f"{SESSIONS} sessions of {SEGMENTS} segments x {FRAMES} frames x 2 streams "
              f"{SIZE[0]}x{SIZE[1]} ({mb:.1f} MB each), {cores} cores")  # fmt: skip
        print(f"limit: one ingest in this process {work_s:.2f} s -> at most "
              f"{cores * 3600 / work_s:.0f} sessions/h on {cores} cores")  # fmt: skip
        rows = []
        embedded = lambda c, r: EmbeddedExecutor(c, r, KINDS, workers=2, poll_s=0.2)  # noqa: E731
        rows.append(("embedded, 2 processes", *_round(embedded, sessions, tmp, "embedded")))
        try:
            import ray

            from server.jobs_ray import RayExecutor
        except ImportError:
            print("ray not installed (the scale extra): Ray rounds skipped")
            ray = None
        for n in RAY_WORKERS if ray else ():
            ray_tmp = Path(tempfile.mkdtemp(prefix="vitamin-ray-"))
            env = {"env_vars": {"PYTHONPATH": str(REPO)}}  # bench.bench_scale:noop
            ray.init(num_cpus=n, _temp_dir=str(ray_tmp), include_dashboard=False,
                     log_to_driver=False, runtime_env=env)  # fmt: skip
            try:
                trip = _ray_round_trip()
                make = lambda c, r: RayExecutor(c, r, KINDS, poll_s=0.2)  # noqa: E731
                rows.append((f"ray, {n} worker(s)", *_round(make, sessions, tmp, f"ray{n}")))
                print(f"limit: bare Ray task round trip with {n} worker(s) {trip * 1e3:.2f} ms")
            finally:
                ray.shutdown()
                shutil.rmtree(ray_tmp, ignore_errors=True)
        print(f"{'executor':<24}{'sessions/h':>12}{'overhead/job':>15}")
        for name, per_hour, noop_s in rows:
            print(f"{name:<24}{per_hour:>12.0f}{noop_s * 1e3:>12.0f} ms")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
