"""Polling for tests and the demo: the one "wait until this is true" of the project."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def wait_until(
    predicate: Callable[[], T],
    what: str = "condition",
    timeout_s: float = 120.0,
    every_s: float = 0.1,
) -> T:
    """The first truthy value of `predicate()`, asked every `every_s`; AssertionError naming
    `what` after `timeout_s` (generous by default: the CI machine is small and shared)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if value := predicate():
            return value
        time.sleep(every_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
