"""Job kinds that hold still until they are cancelled, for the tests of cancellation.

`python -m synth.job_gates serve ...` is `vitamin-server` with these kinds added to the
server's (`synth.live.live_server(..., module="synth.job_gates")`). Each marks its start
in `<data root>/gates/<job id>.started`, so a test waits for a state, never for a time.

- `hold`: reports progress until it is cancelled (the cooperative stop).
- `stuck`: never reports (only a kill stops it).
- `gated_export`: the real export job; at its first progress report it is mid-way (its
  partial folder exists), marks `<id>.midway` and waits until the job is cancelled.
- `stuck_export`: the same, but it stops reporting at that point (only a kill stops it).
- `finish_anyway`: waits until it is cancelled, then returns without reporting (it ends
  `done`: the cancel came too late).
- `steps`: a job that just runs.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from sqlalchemy import select

from server.catalog import Job, JobState
from server.jobs import JobContext, JobKind

LIMIT_S = 300.0  # no gate holds longer (a test that forgot to cancel still ends)
_PARTIALS = "server.exports.jobs:remove_dead_partials"
GATES = {
    "hold": "synth.job_gates:hold",
    "stuck": "synth.job_gates:stuck",
    "gated_export": JobKind("synth.job_gates:gated_export", on_cancel=_PARTIALS),
    "stuck_export": JobKind("synth.job_gates:stuck_export", on_cancel=_PARTIALS),
    "finish_anyway": "synth.job_gates:finish_anyway",
    "steps": "synth.job_gates:steps",
}


def gate(ctx: JobContext, what: str) -> Path:
    path = Path(ctx.root.root) / "gates" / f"{ctx.job_id}.{what}"
    path.parent.mkdir(exist_ok=True)
    path.touch()
    return path


def _running(ctx: JobContext) -> bool:
    with ctx.catalog.session() as db:
        return db.scalar(select(Job.state).where(Job.id == ctx.job_id)) == JobState.RUNNING


def hold(ctx: JobContext) -> str:
    gate(ctx, "started")
    deadline = time.monotonic() + LIMIT_S
    while time.monotonic() < deadline:
        ctx.progress(0.5, "holding")
        time.sleep(0.05)
    return "held to the end"


def stuck(ctx: JobContext) -> str:
    gate(ctx, "started")
    time.sleep(LIMIT_S)
    return "never stopped"


def _export_held(ctx: JobContext, keep_reporting: bool) -> str:
    from server.exports.jobs import run_export_job

    gate(ctx, "started")
    report = ctx.progress

    def progress(fraction: float, message: str = "") -> None:
        if (
            0.0 < fraction < 1.0
            and not (Path(ctx.root.root) / "gates" / f"{ctx.job_id}.midway").exists()
        ):
            gate(ctx, "midway")
            deadline = time.monotonic() + LIMIT_S
            while _running(ctx) and time.monotonic() < deadline:
                time.sleep(0.05)
            if not keep_reporting:
                time.sleep(LIMIT_S)
            time.sleep(0.6)  # past the reporter's half-second: this report reads the state
        report(fraction, message)

    ctx.progress = progress  # type: ignore[method-assign]
    return run_export_job(ctx)


def gated_export(ctx: JobContext) -> str:
    return _export_held(ctx, keep_reporting=True)


def stuck_export(ctx: JobContext) -> str:
    return _export_held(ctx, keep_reporting=False)


def finish_anyway(ctx: JobContext) -> str:
    gate(ctx, "started")
    deadline = time.monotonic() + LIMIT_S
    while _running(ctx) and time.monotonic() < deadline:
        time.sleep(0.05)
    return "finished anyway"


def steps(ctx: JobContext) -> str:
    for i in range(4):
        ctx.progress(i / 4, f"step {i}")
    return "all steps done"


if __name__ == "__main__":
    from server.cli import app
    from server.job_kinds import JOB_KINDS

    JOB_KINDS.update(GATES)  # type: ignore[attr-defined]
    sys.argv[0] = "vitamin-server"
    app()
