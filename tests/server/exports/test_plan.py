"""Planning an export (no image read): tactile gaps counted, SLAM-lost frames cut episodes."""

from __future__ import annotations

import io

import numpy as np

from server.exports.plan import plan_export
from server.exports.registry import get_format
from shared.manifest import write_atomic

from .conftest import OPTIONS


def test_tactile_gaps_are_counted_per_episode(private):
    path = private.derived / "episodes" / "episode_0000.frames.npz"
    with np.load(path) as z:
        table = {k: z[k] for k in z.files}
    allowed = 0.75 * 1e3 / 30  # 3/4 of the tactile period: 25 ms
    before = (np.abs(table["tactile_left_dt_ms"]) > allowed) | (
        np.abs(table["tactile_right_dt_ms"]) > allowed
    )
    table["tactile_left_dt_ms"][10:15] = 40.0  # a dropped frame
    table["tactile_right_dt_ms"][12:18] = -26.0
    table["tactile_left_dt_ms"][20:25] = 18.0  # over half a period: jitter, not a gap
    after = before.copy()
    after[10:18] = True
    buf = io.BytesIO()
    np.savez(buf, **table)
    write_atomic(path, buf.getvalue())
    plan = plan_export([private.session_dir], get_format("umi"), "valid", OPTIONS)
    assert after.sum() > before.sum()
    assert plan.episodes[0].tactile_gaps == after.sum()


def test_lost_frames_cut_an_episode(processed):
    plan = plan_export([processed.session_dir], get_format("umi"), "all", OPTIONS)
    spans = [(e.source_index, int(e.frames[0]), int(e.frames[-1])) for e in plan.episodes]
    assert spans == [(0, 480, 629), (1, 720, 958), (2, 989, 1108)]
    assert any("tracked run of 10 frames (< 24)" in d for d in plan.dropped)
    pretrain = plan_export([processed.session_dir], get_format("pretrain"), None, OPTIONS)
    assert [len(e) for e in pretrain.episodes] == [150, 269, 120]  # no cut without poses
