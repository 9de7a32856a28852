"""The `export` and `dataset` commands of `vitamin-server` (registered by server.cli)."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from types import ModuleType

import typer

dataset_app = typer.Typer(help="Named datasets that grow as sessions are processed")
DataOpt = typer.Option(None, "--data", help="data root (default $VITAMIN_DATA or ./vitamin-data)")
_cli: ModuleType | None = None  # server.cli, for its settings, progress bar and failure line


def _fail(message: str) -> None:
    _cli._fail(message)


def _progress():
    return _cli._progress()


def _settings(data: Path | None):
    return _cli._settings(data)


def export(
    session_ids: list[str] = typer.Argument(..., help="sessions, in dataset order"),
    format: str = typer.Option(..., "--format", help="umi | lerobot | pretrain"),
    out: Path = typer.Option(..., "--out", help="the dataset to write"),
    episodes: str | None = typer.Option(
        None, "--episodes", help="valid | all (default: umi, lerobot valid; pretrain all)"
    ),
    task: str = typer.Option("", "--task", help="task text (LeRobot)"),
    workers: int = typer.Option(0, "--workers", help="decode processes (0: one per CPU)"),
    force: bool = typer.Option(False, "--force", help="replace an existing --out"),
    bimanual: bool = typer.Option(
        False, "--bimanual", help="umi: two grippers recorded at once -> robot0/1, camera0/1"
    ),
    robot0: str | None = typer.Option(
        None,
        "--robot0",
        help="bimanual: the device or session id that is robot0 (default: "
        "the right gripper, UMI's rule)",
    ),
    no_inpaint: bool = typer.Option(
        False, "--no-inpaint", help="keep the ArUco tags in the GoPro images (UMI paints them over)"
    ),
    data: Path | None = DataOpt,
) -> None:
    """Write a dataset from processed sessions (beside --out, then renamed into place)."""
    from server.exports.errors import ExportError
    from server.exports.inpaint import not_inpainted
    from server.exports.run import export_sessions
    from server.exports.spec import ExportOptions
    from server.storage import DataRoot, StorageError

    if episodes not in (None, "valid", "all"):
        _fail(f"--episodes must be valid or all, not {episodes!r}")
    if robot0 is not None and not bimanual:
        _fail("--robot0 is for --bimanual exports")
    root = DataRoot(_settings(data).data)
    try:
        dirs = [root.session_dir(s) for s in session_ids]
    except StorageError as exc:
        _fail(str(exc))
    with _progress() as progress:
        bar = progress.add_task(f"export {format}", total=1.0)
        try:
            result = export_sessions(
                dirs,
                format,
                out,
                episodes=episodes,
                force=force,
                options=ExportOptions(
                    task=task,
                    workers=workers,
                    bimanual=bimanual,
                    robot0=robot0,
                    inpaint_tags=not no_inpaint,
                ),  # fmt: skip
                progress=lambda f, m: progress.update(bar, completed=f, description=m),
            )
        except ExportError as exc:
            _fail(str(exc))
        except KeyboardInterrupt:
            _fail("cancelled; nothing was written at --out")
    stats = result.provenance.stats
    if result.provenance.bimanual:
        b = result.provenance.bimanual
        typer.echo(f"robot0 {b['robot0_device']}, robot1 {b['robot1_device']}: {b['order']}")
    for line in result.provenance.left_out:
        typer.echo(f"left out: {line}")
    for line in not_inpainted(result.provenance.tag_inpainting):
        typer.echo(f"tags not inpainted: {line}")
    typer.echo(
        f"{result.path}: {stats.episodes} episodes, {stats.frames} frames, "
        f"{result.bytes / 1e6:.1f} MB; keys {', '.join(stats.keys)}"
    )


@dataset_app.command("create")
def dataset_create(
    name: str = typer.Argument(...),
    format: str = typer.Option(..., "--format", help="umi | lerobot | pretrain"),
    task: str = typer.Option(..., "--task", help="what the demonstrations do"),
    device: str | None = typer.Option(None, "--device", help="only this device's sessions"),
    since: datetime | None = typer.Option(None, "--since", help="only sessions started since"),
    data: Path | None = DataOpt,
) -> None:
    """Define a dataset and build it from the sessions processed so far."""
    from server.exports import datasets
    from server.exports.errors import ExportError
    from server.storage import DataRoot

    root = DataRoot(_settings(data).data).init()
    try:
        datasets.create(root, name, format, task, device, since)
        _build(root, name)
    except ExportError as exc:
        _fail(str(exc))


@dataset_app.command("build")
def dataset_build(name: str = typer.Argument(...), data: Path | None = DataOpt) -> None:
    """Rebuild a dataset now from every matching processed session."""
    from server.exports.errors import ExportError
    from server.storage import DataRoot

    try:
        _build(DataRoot(_settings(data).data), name)
    except ExportError as exc:
        _fail(str(exc))


@dataset_app.command("list")
def dataset_list(data: Path | None = DataOpt) -> None:
    """Datasets: format, sessions, episodes, frames, last update."""
    from server.exports import datasets
    from server.storage import DataRoot

    for ds in datasets.list_datasets(DataRoot(_settings(data).data)):
        b = ds.last_build
        built = (
            f"{len(b.sessions)} sessions, {b.episodes} episodes, {b.frames} frames, "
            f"updated {b.at:%Y-%m-%d %H:%M}Z"
            if b
            else "not built yet"
        )
        typer.echo(
            f"{ds.name}  {ds.format}  {built}" + (f"  error: {ds.last_error}" * bool(ds.last_error))
        )


def _build(root, name: str) -> None:
    from server.exports import datasets

    with _progress() as progress:
        bar = progress.add_task(f"dataset {name}", total=1.0)
        result = datasets.build(
            root, name, lambda f, m: progress.update(bar, completed=f, description=m)
        )
    if result is None:
        typer.echo(f"dataset {name}: no processed session matches yet; it builds when one does")
    else:
        s = result.provenance.stats
        typer.echo(f"dataset {name}: {result.path} ({s.episodes} episodes, {s.frames} frames)")


def register(app: typer.Typer, cli: ModuleType) -> None:
    global _cli
    _cli = cli
    app.command("export")(export)
    app.add_typer(dataset_app, name="dataset")
