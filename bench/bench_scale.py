"""Job throughput: the embedded executor (a 2-process pool) against the Ray executor with 1,
2 and 4 local Ray workers (`ray.init(num_cpus=n)`), on this machine's cores.

Each round imports the same synthetic sessions into a fresh data root and times their jobs
from release (the executor's workers already up) to the last job's end: sessions per hour.
Then 30 no-op jobs: the wall time per job is the executor's scheduling overhead (claim,
submit, lease, finish in the catalog). Printed beside the limits measured in the same run.

- default: the ingest jobs of small sessions (real MCAP segments of JPEG frames: read,
  checked, indexed, thumbnails written); limits: one ingest run in this process (cores x
  3600 / t is the most sessions per hour these cores give) and a bare Ray task round trip.
- `--process`: full sessions (MCAP, a GoPro clip with two sync phases and a textured room
  between them, an episode, the data root's gripper config and ORB vocabulary:
  `synth.full_session`), each imported with its GoPro file, so `ingest` and then
  `process` (sync, imu, episodes, gripper, slam, filter) run as jobs. Every session must
  come out with a SLAM trajectory and filter verdicts. Limit: one session ingested and
  processed in this process (`process_session`), its stages' seconds printed.

    python -m bench scale
    python -m bench.bench_scale --process [--sessions 4]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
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
PROCESS_SESSIONS = 4
NOOPS = 30
WARM_UP = 4  # no-op jobs that bring every worker up before a timed round
HELD = "held"  # a state no executor claims
RAY_WORKERS = (1, 2, 4)
REPO = Path(__file__).resolve().parents[1]
KINDS = {
    "ingest": JOB_KINDS["ingest"],
    "process": JOB_KINDS["process"],
    "noop": "bench.bench_scale:noop",
}


def noop(ctx) -> str:
    return "nothing"


def _wait_all(catalog: Catalog, timeout_s: float = 1800.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with catalog.session() as s:
            open_jobs = s.query(Job).filter(Job.state.in_([JobState.QUEUED, JobState.RUNNING]))
            if open_jobs.count() == 0:
                failed = s.query(Job).filter(Job.state == JobState.FAILED).all()
                if failed:
                    why = "; ".join(f"{j.kind} {j.session_id}: {j.error}" for j in failed)
                    raise RuntimeError(f"{len(failed)} jobs failed: {why}")
                return
        time.sleep(0.05)
    raise TimeoutError("jobs did not finish")


def _set_state(catalog: Catalog, old: str, new: str) -> None:
    with catalog.session() as s:
        s.execute(update(Job).where(Job.state == old).values(state=new))


class Round:
    """One executor's round: the sessions' jobs, then the no-op jobs."""

    def __init__(self, sessions: list[Path], tmp: Path, gopro: bool, config: Path | None):
        self.sessions, self.tmp, self.gopro, self.config = sessions, tmp, gopro, config

    def run(self, make_executor: Callable, name: str) -> dict:
        """{per_hour, wall_s, noop_s, job_s: {kind: mean seconds}, root}."""
        root = self.tmp / f"root-{name}"
        settings = ServerSettings(data=root)
        if self.config is not None:
            shutil.copytree(self.config, root / "config")
        for s in self.sessions:
            gopro = sorted((s / "gopro").glob("*.MP4")) if self.gopro else []
            import_session(settings, s, gopro)  # queues its ingest job
        catalog = Catalog(settings.resolved_database_url())
        # Hold the ingest jobs while the executor starts its workers (a pool, Ray's
        # processes), so the round times the jobs, not the start-up.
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
        wall_s = time.perf_counter() - t0
        with catalog.session() as s:
            jobs = s.query(Job).filter(Job.kind.in_(["ingest", "process"])).all()
            job_s: dict[str, list[float]] = {}
            for j in jobs:
                job_s.setdefault(j.kind, []).append(j.finished_at - j.started_at)
            for i in range(NOOPS):
                enqueue(s, "noop", f"noop-{i}")
        t0 = time.perf_counter()
        executor.wake()
        _wait_all(catalog)
        noop_s = (time.perf_counter() - t0) / NOOPS
        executor.stop()
        catalog.dispose()
        return {
            "per_hour": len(self.sessions) * 3600 / wall_s,
            "wall_s": wall_s,
            "noop_s": noop_s,
            "job_s": {k: sum(v) / len(v) for k, v in job_s.items()},
            "root": root,
        }


def _ray_round_trip(n: int = 200) -> float:
    import ray

    @ray.remote
    def nothing() -> None:
        return None

    ray.get([nothing.remote() for _ in range(20)])  # workers up
    t0 = time.perf_counter()
    ray.get([nothing.remote() for _ in range(n)])
    return (time.perf_counter() - t0) / n


def _rounds(rnd: Round, check: Callable[[Path], None] | None = None) -> list[tuple[str, dict]]:
    rows = []
    embedded = lambda c, r: EmbeddedExecutor(c, r, KINDS, workers=2, poll_s=0.2)  # noqa: E731
    rows.append(("embedded, 2 processes", rnd.run(embedded, "embedded")))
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
            rows.append((f"ray, {n} worker(s)", rnd.run(make, f"ray{n}")))
            print(f"limit: bare Ray task round trip with {n} worker(s) {trip * 1e3:.2f} ms")
        finally:
            ray.shutdown()
            shutil.rmtree(ray_tmp, ignore_errors=True)
    for name, row in rows:
        if check is not None:
            check(row["root"])
        print(f"  {name}: {row['wall_s']:.1f} s", flush=True)
    return rows


def _load() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


def ingest_bench(tmp: Path, cores: int) -> None:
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
    rows = _rounds(Round(sessions, tmp, gopro=False, config=None))
    print(f"{'executor':<24}{'sessions/h':>12}{'overhead/job':>15}")
    for name, row in rows:
        print(f"{name:<24}{row['per_hour']:>12.0f}{row['noop_s'] * 1e3:>12.0f} ms")


def _require(ok: bool, why: str) -> None:
    if not ok:
        raise RuntimeError(why)


def check_processed(root: Path) -> None:
    """Every session of the data root ran its stages (imu aside), has a SLAM trajectory with
    most fed frames tracked and a filter verdict for every episode; raises RuntimeError
    otherwise (not `assert`: it holds under `python -O` too)."""
    from server.pipeline.derived import SLAM_JSON, SLAM_TRAJECTORY_CSV, derived_dir
    from server.pipeline.process import read_summary
    from server.pipeline.slam.summary import SlamSummary

    sessions = sorted((root / "sessions").iterdir())
    _require(bool(sessions), f"no sessions in {root}")
    for session in sessions:
        summary = read_summary(session)
        _require(summary is not None, f"{session.name}: not processed")
        not_ran = [
            f"{r.name} {r.status}: {r.detail}"
            for r in summary.stages
            if r.status != "ran" and r.name != "imu"  # the synthetic clip has no GPMF
        ]
        _require(not not_ran, f"{session.name}: {'; '.join(not_ran)}")
        derived = derived_dir(session)
        _require((derived / SLAM_TRAJECTORY_CSV).is_file(), f"{session.name}: no trajectory")
        slam = SlamSummary.model_validate_json((derived / SLAM_JSON).read_bytes())
        tracked = f"{session.name}: SLAM tracked {slam.tracked} of {slam.fed_frames} frames"
        _require(slam.tracked > 0.5 * slam.fed_frames, tracked)
        has_verdicts = summary.filter is not None and bool(summary.episodes)
        _require(has_verdicts, f"{session.name}: no verdicts")
        verdicts = {v.index for v in summary.filter.episodes}
        _require(verdicts == {e.index for e in summary.episodes}, f"{session.name}: {verdicts}")


def process_bench(tmp: Path, cores: int, n_sessions: int) -> None:
    from server.pipeline.derived import SLAM_JSON, derived_dir
    from server.pipeline.process import process_session
    from server.pipeline.slam.summary import SlamSummary
    from synth.full_session import (
        SIZE as GOPRO_SIZE,
    )
    from synth.full_session import (
        build_processing_vocabulary,
        processing_scene,
        processing_spec,
        write_processing_config,
    )
    from synth.gopro_session import generate_session

    t0 = time.perf_counter()
    vocab = build_processing_vocabulary(tmp / "ORBvoc.txt")
    config = write_processing_config(tmp / "config", vocab)
    scene = processing_scene()
    card = tmp / "card"
    raws = [
        generate_session(card, processing_spec(scene, f"pi-bench{i}")).session_dir / "raw"
        for i in range(n_sessions)
    ]
    spec = processing_spec(scene, "pi-bench0")
    mb = sum(f.stat().st_size for f in raws[0].rglob("*") if f.is_file()) / 1e6
    print(f"{n_sessions} sessions of {spec.duration_s:.0f} s (sync phases of {spec.phase_s:g}"
          f" s, {len(spec.episodes)} episode, GoPro {GOPRO_SIZE[0]}x{GOPRO_SIZE[1]} "
          f"{spec.gopro_fps} fps, {mb:.1f} MB each), {cores} cores; built in "
          f"{time.perf_counter() - t0:.0f} s, load {_load()}", flush=True)  # fmt: skip
    # the limit: one session ingested and processed in this process, serially
    limit = tmp / "root-limit"
    shutil.copytree(config, limit / "config")
    session = limit / "sessions" / raws[0].parent.name
    shutil.copytree(raws[0], session / "raw")
    t0 = time.perf_counter()
    index_session(session / "raw", derived_dir(session))
    ingest_s = time.perf_counter() - t0
    summary = process_session(session)
    work_s = time.perf_counter() - t0
    check_processed(limit)
    slam = SlamSummary.model_validate_json((derived_dir(session) / SLAM_JSON).read_bytes())
    stages = ", ".join(f"{r.name} {r.seconds:.1f}" for r in summary.stages)
    print(f"limit: one session in this process {work_s:.1f} s (ingest {ingest_s:.1f}, "
          f"{stages}; SLAM {slam.tracked} of {slam.fed_frames} frames tracked) -> at most "
          f"{cores * 3600 / work_s:.0f} sessions/h on {cores} cores; load {_load()}",
          flush=True)  # fmt: skip
    rows = _rounds(Round(raws, tmp, gopro=True, config=config), check_processed)
    print(f"{'executor':<24}{'sessions/h':>12}{'ingest job':>12}{'process job':>13}"
          f"{'overhead/job':>15}")  # fmt: skip
    for name, row in rows:
        js = row["job_s"]
        print(f"{name:<24}{row['per_hour']:>12.0f}{js['ingest']:>10.1f} s"
              f"{js['process']:>11.1f} s{row['noop_s'] * 1e3:>12.0f} ms")  # fmt: skip
    print(f"load average {_load()}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_scale")
    parser.add_argument("--process", action="store_true", help="full sessions: ingest+process")
    parser.add_argument("--sessions", type=int, default=PROCESS_SESSIONS)
    args = parser.parse_args(argv or [])
    cores = os.cpu_count() or 1
    tmp = Path(tempfile.mkdtemp(prefix="vitamin-bench-scale-"))
    try:
        if args.process:
            process_bench(tmp, cores, args.sessions)
        else:
            ingest_bench(tmp, cores)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main(sys.argv[1:])
