"""Ingest: the index of a real session, and a failed rewrite that keeps the previous one."""

from __future__ import annotations

import errno
import os

import pytest

from server.pipeline.derived import INDEX_JSON as INDEX_NAME
from server.pipeline.ingest import SessionIndex, index_session
from synth.live import make_session


def test_index_counts_every_frame(tmp_path):
    raw = make_session(tmp_path / "raw", segments=2, frames=12, seed=3)
    index = index_session(raw, tmp_path / "derived")
    assert index.ok, index.problems
    assert [s.frames for s in index.streams] == [24, 24]
    stored = SessionIndex.model_validate_json((tmp_path / "derived" / INDEX_NAME).read_bytes())
    assert stored == index
    assert all((tmp_path / "derived" / "thumbs" / s.thumbnail).is_file() for s in index.streams)


def test_disk_error_while_rewriting_keeps_the_old_index(tmp_path, monkeypatch):
    raw = make_session(tmp_path / "raw", segments=1, frames=6, seed=4)
    derived = tmp_path / "derived"
    index_session(raw, derived)
    before = (derived / INDEX_NAME).read_bytes()

    def failing_fsync(fd):
        raise OSError(errno.EIO, "Input/output error (injected)")

    monkeypatch.setattr(os, "fsync", failing_fsync)
    with pytest.raises(OSError, match="injected"):
        index_session(raw, derived)
    monkeypatch.undo()
    assert (derived / INDEX_NAME).read_bytes() == before  # whole, and the old one
    assert not [p.name for p in derived.rglob(".*.tmp")]
