"""Job functions for the Ray executor tests (imported by Ray's workers by name)."""

from __future__ import annotations

import os
from pathlib import Path


def where(ctx) -> str:
    """Which Ray task ran the job, and in which process."""
    import ray

    ctx.progress(0.5, "half")
    return f"ray task {ray.get_runtime_context().get_task_id()} pid {os.getpid()}"


def crash_once(ctx) -> str:
    marker = Path(ctx.root.root) / f"crashed-{ctx.job_id}"
    if not marker.exists():
        marker.write_text("x")
        os._exit(3)
    return "survived"


def fails(ctx) -> str:
    raise ValueError("bad input")


def hold(ctx) -> str:
    """Reports progress until it is cancelled (the cooperative stop)."""
    import time

    for _ in range(6000):
        ctx.progress(0.5, "holding")
        time.sleep(0.05)
    return "held to the end"


def stuck(ctx) -> str:
    """Never reports: only `ray.cancel` stops it."""
    import time

    time.sleep(300)
    return "never stopped"
