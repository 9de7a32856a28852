"""Named datasets grow: the `dataset` job queued after a session's processing rebuilds every
dataset the session matches, from all of its matching sessions."""

from __future__ import annotations

import dataclasses

import pytest

from server.exports import datasets
from server.exports.errors import ExportError
from server.exports.jobs import run_dataset_job
from server.jobs import JobContext
from server.storage import DataRoot
from synth.processed_session import EXPORT_SPEC, build_processed_session, copy_processed_session

from .conftest import OPTIONS


def _job(root: DataRoot, session_id: str) -> str:
    ctx = JobContext(0, "dataset", session_id, root, None, lambda f, m: None)
    return run_dataset_job(ctx)


def test_a_dataset_grows_with_each_processed_session(processed, tmp_path):
    root = DataRoot(tmp_path / "root").init()
    first = copy_processed_session(processed, root.root)
    options = OPTIONS.model_copy(update={"workers": 1})
    datasets.create(root, "grow", "pretrain", "squeeze", "pi-synth", None, options)
    datasets.create(root, "elsewhere", "pretrain", "squeeze", "pi-other", None, options)
    assert _job(root, first.session_id) == "grow: 3 episodes, 539 frames"
    grown = datasets.load(root, "grow")
    assert grown.last_build.sessions == [first.session_id]
    assert datasets.load(root, "elsewhere").last_build is None
    second = build_processed_session(root.root, dataclasses.replace(EXPORT_SPEC, seed=22))
    assert _job(root, second.session_id) == "grow: 6 episodes, 1078 frames"
    grown = datasets.load(root, "grow")
    assert grown.last_build.sessions == sorted([first.session_id, second.session_id])
    assert datasets.export_path(root, grown).is_file()
    with pytest.raises(ExportError, match="exists"):
        datasets.create(root, "grow", "umi", "x", None, None)
    with pytest.raises(ExportError, match="not a valid dataset name"):
        datasets.create(root, "../up", "umi", "x", None, None)
