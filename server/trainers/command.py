"""`command`: run an external trainer (UMI's train.py, lerobot-train, ...) on an export.

The command is a template: `{dataset}` and `{out}` are replaced by the export's path and the
run folder (each quoted for the shell when `shell` is on). Its output goes line by line into
the run's log; a non-zero exit fails the run with the status. Cancelling terminates it.
"""

from __future__ import annotations

import contextlib
import os
import shlex
import signal
import subprocess
import threading
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from server.trainers.plugin import Reporter, RunCancelled, Trainer, TrainerError


class CommandConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    command: str = Field(..., min_length=1, description="template with {dataset} and {out}")
    cwd: Path | None = Field(None, description="working folder (default: the run folder)")
    env: dict[str, str] = Field(default_factory=dict, description="extra environment")
    shell: bool = Field(False, description="run through /bin/sh instead of splitting")
    grace_s: float = Field(10.0, gt=0, description="wait after SIGTERM before SIGKILL")


def render(cfg: CommandConfig, dataset: Path, out: Path) -> list[str] | str:
    try:
        if cfg.shell:
            return cfg.command.format(dataset=shlex.quote(str(dataset)), out=shlex.quote(str(out)))
        return [a.format(dataset=str(dataset), out=str(out)) for a in shlex.split(cfg.command)]
    except (KeyError, IndexError, ValueError) as exc:
        raise TrainerError(f"command template: {exc} (use {{dataset}} and {{out}})") from exc


def run(dataset: Path, cfg: CommandConfig, out: Path, reporter: Reporter) -> str:
    argv = render(cfg, dataset, out)
    reporter.log(f"$ {argv if isinstance(argv, str) else shlex.join(argv)}")
    try:
        proc = subprocess.Popen(
            argv,
            shell=cfg.shell,
            cwd=cfg.cwd or out,
            env={**os.environ, **cfg.env},
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            start_new_session=True,  # its children go with it on cancel
        )
    except OSError as exc:
        raise TrainerError(f"cannot start the command: {exc}") from exc
    cancelled = threading.Event()
    watcher = threading.Thread(target=_watch, args=(proc, reporter, cancelled, cfg.grace_s))
    watcher.daemon = True
    watcher.start()
    for line in proc.stdout:
        reporter.log(line)
    status = proc.wait()
    watcher.join(timeout=1)
    if cancelled.is_set():
        raise RunCancelled(f"cancelled; the command ended with status {status}")
    if status != 0:
        raise TrainerError(f"the command exited with status {status}")
    return "the command exited with status 0"


def _watch(proc: subprocess.Popen, reporter: Reporter, cancelled, grace_s: float) -> None:
    while proc.poll() is None:
        if reporter.cancelled():
            cancelled.set()
            _signal(proc, signal.SIGTERM)
            try:
                proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                _signal(proc, signal.SIGKILL)
            return
        try:
            proc.wait(0.5)
        except subprocess.TimeoutExpired:
            continue


def _signal(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)


TRAINER = Trainer(
    name="command",
    summary="an external trainer from a command template ({dataset}, {out})",
    export_format="any",
    config_model=CommandConfig,
    run=run,
)
