"""The trainer plugin interface and its discovery through entry points."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from importlib import import_module
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, Protocol

from pydantic import BaseModel, ValidationError

ENTRY_POINT_GROUP = "vitamin.trainers"


class TrainerError(RuntimeError):
    """A run cannot start or cannot go on; the message says why."""


class DatasetRefused(TrainerError):
    """The dataset is not of the format, or lacks the keys, the trainer reads."""


class LossNotFinite(TrainerError):
    def __init__(self, step: int, loss: float) -> None:
        super().__init__(f"loss is {loss} at step {step}: stopped (lower the learning rate?)")
        self.step, self.loss = step, loss


class RunCancelled(TrainerError):
    """The run was asked to stop; what it saved stays."""


class Reporter(Protocol):
    """What a run function reports to (the job, the CLI, a test)."""

    def progress(self, fraction: float, message: str = "") -> None: ...
    def metrics(self, step: int, **values: float) -> None: ...
    def log(self, line: str) -> None: ...
    def cancelled(self) -> bool: ...


RunFunction = Callable[[Path, Any, Path, Reporter], str]


def train_extra_run(module: str, trainer: str) -> RunFunction:
    """A run function that imports `module`'s `train` when it runs: torch and the rest of the
    train extra load only for a run, and a missing extra is a TrainerError saying what to add."""

    def run(dataset: Path, cfg: Any, out: Path, reporter: Reporter) -> str:
        try:
            train = import_module(module).train
        except ImportError as exc:
            message = f"{trainer} needs the train extra (pip install 'vitamin[train]'): {exc}"
            raise TrainerError(message) from exc
        return train(dataset, cfg, out, reporter)

    return run


@dataclass(frozen=True)
class Trainer:
    """A trainer declares what it reads and how it is configured, and runs."""

    name: str
    summary: str
    export_format: str  # "umi" | "pretrain" | "lerobot" | "any"
    config_model: type[BaseModel]
    run: RunFunction  # (dataset path, validated config, output folder, reporter) -> summary
    check_dataset: Callable[[Path], None] | None = None  # raises DatasetRefused, cheaply

    def validate_config(self, values: dict[str, Any]) -> BaseModel:
        """The config from `values`, or a TrainerError naming every field that is wrong."""
        try:
            return self.config_model.model_validate(values)
        except ValidationError as exc:
            problems = "; ".join(
                f"{'.'.join(str(p) for p in e['loc']) or '(config)'}: {e['msg']}"
                for e in exc.errors()
            )
            raise TrainerError(f"{self.name} config: {problems}") from exc


def discover() -> tuple[dict[str, Trainer], dict[str, str]]:
    """Installed trainers by name (entry-point group `vitamin.trainers`), and the reason
    for each one that cannot load (e.g. torch missing: `pip install vitamin[train]`)."""
    found: dict[str, Trainer] = {}
    broken: dict[str, str] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            trainer = ep.load()
        except ImportError as exc:
            broken[ep.name] = f"cannot import {ep.value}: {exc}"
            continue
        if isinstance(trainer, Trainer):
            found[ep.name] = trainer
        else:
            broken[ep.name] = f"{ep.value} is not a Trainer"
    return dict(sorted(found.items())), broken


def get_trainer(name: str) -> Trainer:
    trainers, broken = discover()
    if name in broken:
        raise TrainerError(f"trainer {name} is not usable: {broken[name]}")
    if name not in trainers:
        known = ", ".join(trainers) or "none installed"
        raise TrainerError(f"no trainer {name!r} (installed: {known})")
    return trainers[name]
