"""GoPro file names and chapters.

A GoPro splits one recording into chapters of ~4 GB. HERO6 and later name them
`GXccnnnn.MP4` (HEVC) or `GHccnnnn.MP4` (AVC): `cc` the chapter (01, 02, ...), `nnnn` the
recording number. HERO5 and older name the first chapter `GOPRnnnn.MP4` and the next ones
`GPccnnnn.MP4` (cc from 01). Chapters of one recording are played back to back.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

_NEW = re.compile(r"^G([XH])(\d{2})(\d{4})\.MP4$", re.IGNORECASE)
_OLD_FIRST = re.compile(r"^GOPR(\d{4})\.MP4$", re.IGNORECASE)
_OLD_NEXT = re.compile(r"^GP(\d{2})(\d{4})\.MP4$", re.IGNORECASE)


@dataclass(frozen=True, order=True)
class ChapterName:
    recording: int  # the 4-digit file number shared by all chapters of one recording
    chapter: int  # 1 for the first chapter
    family: str  # "GX", "GH" or "GOPR"
    name: str


def parse_chapter_name(name: str) -> ChapterName | None:
    """The chapter a GoPro file name stands for, or None if it is not a GoPro video name."""
    if m := _NEW.match(name):
        return ChapterName(int(m[3]), int(m[2]), "G" + m[1].upper(), name)
    if m := _OLD_FIRST.match(name):
        return ChapterName(int(m[1]), 1, "GOPR", name)
    if m := _OLD_NEXT.match(name):
        return ChapterName(int(m[2]), int(m[1]) + 1, "GOPR", name)
    return None


def group_recordings(paths: Iterable[Path]) -> list[list[Path]]:
    """Group GoPro files into recordings, each a list of chapters in playback order.

    Files whose names are not GoPro chapter names form recordings of their own, in name order.
    """
    named: dict[tuple[str, int], list[tuple[int, Path]]] = {}
    others: list[Path] = []
    for p in paths:
        c = parse_chapter_name(Path(p).name)
        if c is None:
            others.append(Path(p))
        else:
            named.setdefault((c.family, c.recording), []).append((c.chapter, Path(p)))
    groups = [
        [p for _, p in sorted(ch)] for _, ch in sorted(named.items(), key=lambda kv: kv[0][1])
    ]
    return groups + [[p] for p in sorted(others)]
