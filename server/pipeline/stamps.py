"""Input stamps per stage (`derived/.stamps.json`): a stage whose inputs (size and mtime of
each file) and version are unchanged, and whose outputs all exist, is skipped."""

from __future__ import annotations

import json
import os
from pathlib import Path

from pydantic import BaseModel, Field

from shared.manifest import write_atomic

STAMPS = ".stamps.json"


class StageStamp(BaseModel):
    version: int
    # path relative to the session ("../../config/..." for the data root's) -> (size, mtime_ns)
    inputs: dict[str, tuple[int, int]]
    outputs: list[str]


class Stamps(BaseModel):
    stages: dict[str, StageStamp] = Field(default_factory=dict)


def file_stamps(session_dir: Path, paths: list[Path]) -> dict[str, tuple[int, int]]:
    out = {}
    for p in sorted(paths):
        st = p.stat()
        out[os.path.relpath(p, session_dir)] = (st.st_size, st.st_mtime_ns)
    return out


def load(session_dir: Path) -> Stamps:
    path = Path(session_dir) / "derived" / STAMPS
    try:
        return Stamps.model_validate(json.loads(path.read_bytes()))
    except (OSError, ValueError):
        return Stamps()


def save(session_dir: Path, stamps: Stamps) -> None:
    derived = Path(session_dir) / "derived"
    derived.mkdir(parents=True, exist_ok=True)
    write_atomic(derived / STAMPS, stamps.model_dump_json(indent=1).encode())


def is_current(session_dir: Path, stamps: Stamps, stage: str, want: StageStamp) -> bool:
    have = stamps.stages.get(stage)
    if have is None or have.version != want.version or have.inputs != want.inputs:
        return False
    return all((Path(session_dir) / "derived" / o).exists() for o in have.outputs)
