"""What a pipeline stage declares (docs/pipeline.md).

A stage is one module under `server/pipeline/` that defines `STAGE = Stage(...)` and is
listed once in `server.pipeline.registry.STAGES`. The runner (`server.pipeline.process`)
orders the stages by `needs` and `uses`, runs those whose input stamps changed, and removes
a stage's outputs when it is skipped or refused, and those of everything that needs it.

A stage's `inputs` and `run` may raise; `run` returns a one-line detail for the report:
- `StageSkipped("reason")`: the stage does not apply to this session (no IMU track, no
  gripper config). Stages that `need` it are skipped too; stages that only `use` it run
  without it (`StageContext.absent` says why it is missing).
- `StageRefused("reason")`: the stage should apply but cannot (no sync phase, a SLAM crash).
  Stages that `need` it are blocked; `process` writes its report, then fails with the
  reason.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from server.pipeline.derived import DERIVED_DIR
from shared.manifest import SessionManifest, read_manifest


class StageSkipped(Exception):
    """The stage does not apply to this session; the message says why."""


class StageRefused(Exception):
    """The stage applies but cannot run on this input; the message says why."""


Progress = Callable[[float, str], None]  # (fraction 0..1, message): the one progress type


@dataclass
class StageContext:
    """What a stage's `inputs` and `run` get: the session's folders and lazily read facts."""

    session_dir: Path
    progress: Progress = field(default=lambda fraction, message: None)
    # stage name -> why it left no outputs in this run (skipped, refused, not registered),
    # for the stages this one uses: a rule that needs their files can say why they are absent
    absent: dict[str, str] = field(default_factory=dict)

    @property
    def raw(self) -> Path:
        return self.session_dir / "raw"

    @property
    def derived(self) -> Path:
        return self.session_dir / DERIVED_DIR

    @property
    def data_root(self) -> Path:
        """`<data root>` (sessions live in `<data root>/sessions/<id>`)."""
        return self.session_dir.parent.parent

    @cached_property
    def manifest(self) -> SessionManifest:
        return read_manifest(self.raw)

    @cached_property
    def gopro_files(self) -> list[Path]:
        """The chapters of the session's GoPro recording (raw/gopro/), in order."""
        from server.pipeline.video import session_gopro_files

        return session_gopro_files(self.raw)

    @cached_property
    def chapters(self):
        """`gopro_files` probed (`server.pipeline.video.Chapter`); an unreadable or missing
        video refuses the stage asking for it."""
        from server.pipeline.video import VideoError, probe_chapters

        if not self.gopro_files:
            raise StageRefused("no GoPro video in raw/gopro: nothing to align")
        try:
            return probe_chapters(self.gopro_files)
        except VideoError as exc:
            raise StageRefused(str(exc)) from exc


@dataclass(frozen=True)
class Stage:
    name: str
    version: int  # bump when the code changes what the stage writes
    run: Callable[[StageContext], str]
    # files (outside derived/) whose size + mtime decide whether the stage is stale; the
    # outputs of the stages it needs or uses are added by the runner
    inputs: Callable[[StageContext], list[Path]]
    outputs: tuple[str, ...]  # paths relative to derived/ (files or folders)
    needs: tuple[str, ...] = ()  # must have run; skipped or refused -> this one does not run
    uses: tuple[str, ...] = ()  # read when present (e.g. slam uses imu): ordered after them
    description: str = ""
