"""Job functions for the executor tests (imported by the spawned pool workers by name)."""

from __future__ import annotations

import os
from pathlib import Path


def steps(ctx) -> str:
    for i in range(4):
        ctx.progress(i / 4, f"step {i}")
    return "all steps done"


def fails(ctx) -> str:
    raise ValueError("the input is wrong in a way a retry cannot fix")


def crash_once(ctx) -> str:
    """Dies (like a segfault or OOM kill) on the first attempt, works on the second."""
    marker = Path(ctx.root.root) / f"crashed-{ctx.job_id}"
    if not marker.exists():
        marker.write_text("x")
        os._exit(3)
    return "survived"


def always_crash(ctx) -> str:
    os._exit(4)
