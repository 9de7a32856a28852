"""Input stamps per stage (`derived/.stamps.json`): a stage whose version and inputs (size
and mtime of each file; a folder counts as the files in it) are unchanged since it last
ran, and whose outputs all exist, is current and is not run again."""

from __future__ import annotations

import json
import os
from pathlib import Path

from pydantic import BaseModel, Field

from server.pipeline.derived import STAMPS, derived_dir, save_model


class StageStamp(BaseModel):
    version: int
    # path relative to the session ("../../config/..." for the data root's) -> (size, mtime_ns)
    inputs: dict[str, tuple[int, int]]
    outputs: list[str]  # relative to derived/, the outputs the stage wrote


class Stamps(BaseModel):
    stages: dict[str, StageStamp] = Field(default_factory=dict)


def _files(path: Path) -> list[Path]:
    if path.is_dir():
        return sorted(p for p in path.rglob("*") if p.is_file())
    return [path] if path.exists() else []


def file_stamps(session_dir: Path, paths: list[Path]) -> dict[str, tuple[int, int]]:
    """(size, mtime_ns) of every existing file of `paths` (folders expanded), by path
    relative to the session; a path that does not exist is not stamped."""
    out = {}
    for p in sorted({f for path in paths for f in _files(Path(path))}):
        st = p.stat()
        out[os.path.relpath(p, session_dir)] = (st.st_size, st.st_mtime_ns)
    return out


def load(session_dir: Path) -> Stamps:
    path = derived_dir(session_dir) / STAMPS
    try:
        return Stamps.model_validate(json.loads(path.read_bytes()))
    except (OSError, ValueError):
        return Stamps()


def save(session_dir: Path, stamps: Stamps) -> None:
    save_model(derived_dir(session_dir) / STAMPS, stamps)


def is_current(session_dir: Path, stamps: Stamps, stage: str, want: StageStamp) -> bool:
    have = stamps.stages.get(stage)
    if have is None or have.version != want.version or have.inputs != want.inputs:
        return False
    return all((derived_dir(session_dir) / o).exists() for o in have.outputs)
