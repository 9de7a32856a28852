"""Which process did something, and whether it still runs: "host:pid" names in the catalog
(a job's worker, a GoPro check's owner) and pid files beside partial outputs."""

from __future__ import annotations

import os
import socket


def process_name() -> str:
    """This process as "host:pid"."""
    return f"{socket.gethostname()}:{os.getpid()}"


def pid_alive(pid: int) -> bool:
    """Whether a process of this host has `pid` (one of another user's counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def local_pid(name: str) -> int | None:
    """The pid of a "host:pid" name of this host; None for another host's, or not a name."""
    host, _, pid = name.rpartition(":")
    return int(pid) if host == socket.gethostname() and pid.isdigit() else None


def gone_from_this_host(name: str) -> bool:
    """Whether "host:pid" names a process of this host that no longer runs (a process of
    another host, or a name that is not one, cannot be known to be gone)."""
    pid = local_pid(name)
    return pid is not None and not pid_alive(pid)
