"""The exports under `<data root>/exports/`, found by their provenance files."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

from pydantic import BaseModel, ValidationError

from server.exports.errors import ExportError
from server.exports.run import PARTIAL, Provenance, size_of
from server.storage import DataRoot

SUFFIX = ".provenance.json"


class ExportView(BaseModel):
    name: str  # path under exports/
    format: str
    bytes: int
    episodes: int
    frames: int
    sessions: list[str]
    created_at: datetime
    is_file: bool


def list_exports(root: DataRoot) -> list[ExportView]:
    out = []
    for prov_path in sorted(root.exports.glob(f"**/*{SUFFIX}")):
        if PARTIAL in str(prov_path.relative_to(root.exports)):
            continue
        path = prov_path.with_name(prov_path.name.removesuffix(SUFFIX))
        if not path.exists():
            continue
        try:
            prov = Provenance.model_validate_json(prov_path.read_bytes())
        except (OSError, ValidationError):
            continue
        out.append(
            ExportView(
                name=str(path.relative_to(root.exports)),
                format=prov.format,
                bytes=size_of(path),
                episodes=prov.stats.episodes,
                frames=prov.stats.frames,
                sessions=[s.session_id for s in prov.sessions],
                created_at=prov.created_at,
                is_file=path.is_file(),
            )
        )
    return out


def export_path(root: DataRoot, name: str) -> Path:
    """The export named `name` (a path under exports/ from `list_exports`)."""
    try:
        path = (root.exports / name).resolve()
    except (OSError, ValueError) as exc:  # a NUL byte, a loop of links
        raise ExportError(f"not an export: {name!r}") from exc
    if root.exports.resolve() not in path.parents or PARTIAL in name or "\0" in name:
        raise ExportError(f"not an export: {name!r}")
    if not path.exists() or not path.with_name(path.name + SUFFIX).exists():
        raise ExportError(f"no export named {name!r}")
    return path
