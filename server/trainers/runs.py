"""Training runs: a folder per run under `<data root>/runs/<id>/`, and the `train` job.

A run folder holds `run.json` (trainer, dataset, state, message), `config.json` (the
validated config), `metrics.jsonl` (one JSON object per report), `log.txt`, `checkpoints/`
and whatever the trainer saves. A file `CANCEL` in it asks the run to stop; the trainer
then keeps its last checkpoint.
"""

from __future__ import annotations

import json
import re
import secrets
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel

from server.trainers.plugin import RunCancelled, Trainer, TrainerError, get_trainer
from shared.manifest import write_atomic

RUN_JSON = "run.json"
CONFIG_JSON = "config.json"
METRICS = "metrics.jsonl"
LOG = "log.txt"
CANCEL = "CANCEL"
CHECKPOINTS = "checkpoints"
RUN_ID = re.compile(r"^[0-9]{8}-[0-9]{6}-[a-z0-9_-]{1,40}-[0-9a-f]{6}$")
RunState = Literal["queued", "running", "done", "failed", "cancelled"]


class RunInfo(BaseModel):
    id: str
    trainer: str
    dataset: str
    state: RunState = "queued"
    message: str = ""
    created_at: float
    finished_at: float | None = None
    job_id: int | None = None
    last_step: int | None = None


def run_dir(runs_root: Path, run_id: str) -> Path:
    if not RUN_ID.fullmatch(run_id):
        raise TrainerError(f"not a run id: {run_id!r}")
    return Path(runs_root) / run_id


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """`key=value` pairs (dotted keys nest; values are JSON when they parse, else text)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise TrainerError(f"--set wants key=value, got {item!r}")
        try:
            value = json.loads(raw)
        except ValueError:
            value = raw
        node = out
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def resolve_export(exports_root: Path, dataset: str) -> Path:
    """An export by path, or by its name under `<data root>/exports/`."""
    path = Path(dataset).expanduser()
    if path.exists():
        return path.resolve()
    named = Path(exports_root) / dataset
    if "/" not in dataset and named.exists():
        return named
    raise TrainerError(
        f"no dataset {dataset!r} (neither a path nor an export under {exports_root})"
    )


def create_run(runs_root: Path, trainer: Trainer, dataset: Path, values: dict[str, Any]) -> RunInfo:
    """Validate the config and the dataset, then make the run folder (state `queued`)."""
    config = trainer.validate_config(values)
    if trainer.check_dataset is not None:
        trainer.check_dataset(dataset)
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    info = RunInfo(
        id=f"{stamp}-{trainer.name}-{secrets.token_hex(3)}",
        trainer=trainer.name,
        dataset=str(dataset),
        created_at=time.time(),
    )
    folder = run_dir(runs_root, info.id)
    (folder / CHECKPOINTS).mkdir(parents=True)
    write_atomic(folder / CONFIG_JSON, config.model_dump_json(indent=2).encode())
    save_info(folder, info)
    return info


def save_info(folder: Path, info: RunInfo) -> None:
    write_atomic(folder / RUN_JSON, info.model_dump_json(indent=2).encode())


def load_info(folder: Path) -> RunInfo:
    return RunInfo.model_validate_json((folder / RUN_JSON).read_bytes())


def read_metrics(folder: Path) -> list[dict[str, float]]:
    try:
        lines = (folder / METRICS).read_text().splitlines()
    except OSError:
        return []
    rows = []
    for line in lines:
        try:
            rows.append(json.loads(line))
        except ValueError:
            continue  # a line cut short by a kill
    return rows


def request_cancel(folder: Path) -> None:
    (folder / CANCEL).touch()


class RunReporter:
    """Writes a run's metrics and log into its folder and forwards progress."""

    def __init__(
        self,
        folder: Path,
        progress: Callable[[float, str], None] | None = None,
        echo: Callable[[str], None] | None = None,
    ) -> None:
        self.folder = folder
        self._progress, self._echo = progress, echo
        self._metrics = open(folder / METRICS, "a", buffering=1)
        self._log = open(folder / LOG, "a", buffering=1)
        self.last_step: int | None = None

    def progress(self, fraction: float, message: str = "") -> None:
        if self._progress is not None:
            self._progress(max(0.0, min(1.0, fraction)), message)

    def metrics(self, step: int, **values: float) -> None:
        self.last_step = step
        row = {"step": step, "time": round(time.time(), 3)}
        row.update({k: float(v) for k, v in values.items()})
        self._metrics.write(json.dumps(row) + "\n")

    def log(self, line: str) -> None:
        self._log.write(line.rstrip("\n") + "\n")
        if self._echo is not None:
            self._echo(line.rstrip("\n"))

    def cancelled(self) -> bool:
        return (self.folder / CANCEL).exists()

    def close(self) -> None:
        self._metrics.close()
        self._log.close()


def execute(
    folder: Path,
    progress: Callable[[float, str], None] | None = None,
    echo: Callable[[str], None] | None = None,
    job_id: int | None = None,
) -> RunInfo:
    """Run the run in `folder` to its end; its state and message say how it ended."""
    info = load_info(folder)
    info.state, info.job_id = "running", job_id if job_id is not None else info.job_id
    save_info(folder, info)
    reporter = RunReporter(folder, progress, echo)
    try:
        trainer = get_trainer(info.trainer)
        config = trainer.validate_config(json.loads((folder / CONFIG_JSON).read_bytes()))
        info.message = trainer.run(Path(info.dataset), config, folder, reporter) or "done"
        info.state = "done"
    except RunCancelled as exc:
        info.state, info.message = "cancelled", str(exc)
    except TrainerError as exc:
        info.state, info.message = "failed", str(exc)
    except Exception as exc:
        info.state, info.message = "failed", f"{type(exc).__name__}: {exc}"
    finally:
        reporter.log(f"run {info.state}: {info.message}")
        reporter.close()
        info.finished_at, info.last_step = time.time(), reporter.last_step
        save_info(folder, info)
    return info


def run_job(ctx) -> str:
    """The `train` job: params {"run_id": ...}, a run folder made by `create_run`.

    The job's cancel reaches the trainer as the run's cancel flag (`request_cancel`), so it
    stops at its next check and keeps its last checkpoint; the job then ends `cancelled`."""
    from server.jobs import JobCancelled, JobError

    folder = run_dir(ctx.root.runs, str(ctx.params.get("run_id", "")))
    if not (folder / RUN_JSON).is_file():
        raise JobError(f"no run folder {folder}")

    def progress(fraction: float, message: str) -> None:
        try:
            ctx.progress(fraction, message)
        except JobCancelled:
            request_cancel(folder)

    info = execute(folder, progress=progress, job_id=ctx.job_id)
    if info.state == "failed":
        raise JobError(info.message)
    if info.state == "cancelled":
        raise JobCancelled(f"run {info.id} cancelled: {info.message}")
    return f"run {info.id} {info.state}: {info.message}"


def after_cancel(root, params: dict) -> None:
    """The `train` kind's `on_cancel`: a run whose job was cancelled before it ran, or whose
    worker was killed, is recorded as cancelled."""
    folder = run_dir(root.runs, str(params.get("run_id", "")))
    if not (folder / RUN_JSON).is_file():
        return
    info = load_info(folder)
    if info.state in ("queued", "running"):
        info.state, info.message = "cancelled", "its job was cancelled"
        info.finished_at = time.time()
        save_info(folder, info)


def start_run_job(catalog, runs_root: Path, trainer_name: str, dataset: Path, values: dict):
    """Make a run and queue its `train` job; returns the RunInfo (with its job id)."""
    from server.jobs import enqueue

    info = create_run(runs_root, get_trainer(trainer_name), dataset, values)
    with catalog.session() as s:
        job = enqueue(s, "train", None, max_attempts=1, params={"run_id": info.id})
        info.job_id = job.id
    save_info(run_dir(runs_root, info.id), info)
    return info


def list_runs(runs_root: Path) -> list[RunInfo]:
    runs = []
    for folder in sorted(Path(runs_root).glob("*"), reverse=True):
        if RUN_ID.fullmatch(folder.name) and (folder / RUN_JSON).is_file():
            try:
                runs.append(load_info(folder))
            except (OSError, ValueError):
                continue
    return runs
