"""Named datasets that grow: every valid episode of the matching sessions, in one export.

A dataset is a folder `<data root>/exports/<name>/` holding `dataset.json` (its definition
and last build) and the export itself (`dataset.zarr.zip`, or `lerobot/`). When a session
finishes processing, a `dataset` job rebuilds every dataset the session matches. Every
format is rebuilt rather than appended: the zip stores and LeRobot's per-camera video files
cannot take new episodes without rewriting them, and a rebuild beside the old copy keeps
the never-half-written rule (the old dataset stays in place until the new one is
complete).
"""

from __future__ import annotations

import re
from datetime import UTC, datetime
from pathlib import Path

from pydantic import BaseModel, Field

from server.exports.errors import ExportError
from server.exports.plan import load_session
from server.exports.registry import get_format
from server.exports.run import ExportResult, export_sessions
from server.exports.spec import ExportOptions, Progress
from server.storage import DataRoot
from shared.manifest import read_manifest, write_atomic

DEFINITION = "dataset.json"
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"


class DatasetBuild(BaseModel):
    at: datetime
    sessions: list[str]
    episodes: int
    frames: int
    bytes: int


class Dataset(BaseModel):
    name: str = Field(pattern=NAME_PATTERN)
    format: str
    task: str
    device: str | None = None
    since: datetime | None = None
    created_at: datetime
    last_build: DatasetBuild | None = None
    last_error: str | None = None
    options: ExportOptions = Field(default_factory=ExportOptions)


def dataset_dir(root: DataRoot, name: str) -> Path:
    if not re.match(NAME_PATTERN, name):
        raise ExportError(f"not a valid dataset name: {name!r}")
    return root.exports / name


def export_path(root: DataRoot, ds: Dataset) -> Path:
    fmt = get_format(ds.format)
    return dataset_dir(root, ds.name) / (f"dataset{fmt.suffix}" if fmt.is_file else ds.format)


def save(root: DataRoot, ds: Dataset) -> None:
    d = dataset_dir(root, ds.name)
    d.mkdir(parents=True, exist_ok=True)
    write_atomic(d / DEFINITION, ds.model_dump_json(indent=2).encode())


def load(root: DataRoot, name: str) -> Dataset:
    path = dataset_dir(root, name) / DEFINITION
    if not path.exists():
        raise ExportError(f"no dataset named {name!r}")
    return Dataset.model_validate_json(path.read_bytes())


def list_datasets(root: DataRoot) -> list[Dataset]:
    if not root.exports.is_dir():
        return []
    return [
        Dataset.model_validate_json(p.read_bytes())
        for p in sorted(root.exports.glob(f"*/{DEFINITION}"))
    ]


def create(
    root: DataRoot,
    name: str,
    fmt: str,
    task: str,
    device: str | None,
    since: datetime | None,
    options: ExportOptions | None = None,
) -> Dataset:
    get_format(fmt)
    if (dataset_dir(root, name) / DEFINITION).exists():
        raise ExportError(f"a dataset named {name!r} exists")
    if since is not None and since.tzinfo is None:
        since = since.replace(tzinfo=UTC)
    options = (options or ExportOptions()).model_copy(update={"task": task})
    if options.bimanual:
        raise ExportError("a named dataset is single-gripper: export two grippers with --bimanual")
    ds = Dataset(name=name, format=fmt, task=task, device=device, since=since,
                 created_at=datetime.now(UTC), options=options)  # fmt: skip
    save(root, ds)
    return ds


def matches(ds: Dataset, session_dir: Path) -> bool:
    try:
        m = read_manifest(session_dir / "raw")
    except (OSError, ValueError):
        return False
    if ds.device is not None and m.device_id != ds.device:
        return False
    return ds.since is None or m.started_at >= ds.since


def ready_sessions(root: DataRoot, ds: Dataset) -> tuple[list[Path], list[str]]:
    """Matching sessions whose derived files the format needs are all there, in start order;
    and a note per matching session left out."""
    needs = get_format(ds.format).needs
    ready, notes = [], []
    for d in sorted(p for p in root.sessions.glob("*") if (p / "raw").is_dir()):
        if not matches(ds, d):
            continue
        try:
            load_session(d, needs)
        except ExportError as exc:
            notes.append(str(exc))
            continue
        ready.append(d)
    return ready, notes


def build(root: DataRoot, name: str, progress: Progress | None = None) -> ExportResult | None:
    """Rebuild the dataset from its matching sessions (None when none is ready yet)."""
    ds = load(root, name)
    sessions, _ = ready_sessions(root, ds)
    if not sessions:
        return None
    try:
        result = export_sessions(
            sessions,
            ds.format,
            export_path(root, ds),
            episodes="valid",
            force=True,
            options=ds.options,
            progress=progress,
        )
    except ExportError as exc:
        ds.last_error = str(exc)
        save(root, ds)
        raise
    prov = result.provenance
    ds.last_build = DatasetBuild(
        at=prov.created_at,
        sessions=[s.session_id for s in prov.sessions],
        episodes=prov.stats.episodes,
        frames=prov.stats.frames,
        bytes=result.bytes,
    )
    ds.last_error = None
    save(root, ds)
    return result


def datasets_for_session(root: DataRoot, session_id: str) -> list[Dataset]:
    d = root.session_dir(session_id)
    return [ds for ds in list_datasets(root) if matches(ds, d)]
