"""The `train` and `policy serve` commands' bodies (server/cli.py keeps their signatures)."""

from __future__ import annotations

import json
import signal
from collections.abc import Callable
from pathlib import Path

import typer
from pydantic import BaseModel

from server.storage import DataRoot
from server.trainers import runs
from server.trainers.plugin import TrainerError, get_trainer


def read_config_file(path: Path) -> dict:
    try:
        text = path.read_text()
    except OSError as exc:
        raise TrainerError(f"cannot read config {path}: {exc.strerror}") from exc
    try:
        if path.suffix in (".yaml", ".yml"):
            import yaml

            values = yaml.safe_load(text) or {}
        else:
            values = json.loads(text)
    except Exception as exc:  # json.JSONDecodeError, yaml.YAMLError
        raise TrainerError(f"config {path} does not parse: {exc}") from exc
    if not isinstance(values, dict):
        raise TrainerError(f"config {path} is not a mapping of fields")
    return values


def describe_config(model: type[BaseModel], indent: str = "") -> list[str]:
    lines = []
    for name, field in model.model_fields.items():
        default = field.get_default(call_default_factory=True)
        if isinstance(default, BaseModel):
            lines.append(f"{indent}{name}:  {field.description or ''}".rstrip())
            lines += describe_config(type(default), indent + "  ")
            continue
        shown = "(required)" if field.is_required() else json.dumps(default, default=str)
        note = f"  # {field.description}" if field.description else ""
        lines.append(f"{indent}{name} = {shown}{note}")
    return lines


def run_train(trainer_name, dataset, config, overrides, show_config, settings, progress, fail):
    try:
        trainer = get_trainer(trainer_name)
        if show_config:
            typer.echo(f"{trainer.name}: {trainer.summary} (reads: {trainer.export_format})")
            typer.echo("\n".join(describe_config(trainer.config_model)))
            return
        if not dataset:
            fail("--dataset is required (an export's path or name)")
        root = DataRoot(settings.data).init()
        values = read_config_file(config) if config else {}
        values = runs.merge(values, runs.parse_overrides(overrides))
        path = runs.resolve_export(root.exports, dataset)
        info = runs.create_run(root.runs, trainer, path, values)
    except TrainerError as exc:
        fail(str(exc))
    folder = runs.run_dir(root.runs, info.id)
    typer.echo(f"run {info.id}: {folder}")
    previous = signal.signal(signal.SIGINT, lambda *_: runs.request_cancel(folder))
    try:
        with progress() as bar:
            task = bar.add_task(trainer.name, total=1.0)
            info = runs.execute(
                folder,
                progress=lambda f, m: bar.update(task, completed=f, description=m),
                echo=bar.console.print if trainer.name == "command" else None,
            )
    finally:
        signal.signal(signal.SIGINT, previous)
    if info.state != "done":
        fail(f"run {info.id} {info.state}: {info.message}")
    typer.echo(info.message)


def serve_policy(checkpoint: Path, host: str, port: int, device: str, fail: Callable) -> None:
    import uvicorn

    from server.trainers.serve import create_policy_app

    try:
        app = create_policy_app(checkpoint, device)
    except TrainerError as exc:
        fail(str(exc))
    uvicorn.run(app, host=host, port=port, log_level="info")
