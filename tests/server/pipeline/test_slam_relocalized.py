"""The check of relocalised stretches against a second run, on trajectories built here."""

from __future__ import annotations

import numpy as np

from server.pipeline.slam.relocalized import (
    Stretch,
    compare_stretches,
    drop_stretches,
    judge_by_tag,
    relocalized_stretches,
)
from server.pipeline.trajectory import Trajectory


def _traj(xyz: np.ndarray, lost: np.ndarray) -> Trajectory:
    n = len(xyz)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = xyz
    T[lost] = np.nan
    return Trajectory(np.arange(n), np.arange(n) / 60, np.where(lost, 4, 2), lost.copy(),
                      np.zeros(n, bool), T)  # fmt: skip


def _path(n: int = 100) -> np.ndarray:
    t = np.linspace(0, 1, n)
    return np.column_stack([0.5 * t, 0.2 * np.sin(3 * t), 0.3 + 0.1 * t**2])


def _lost(*spans: tuple[int, int], n: int = 100) -> np.ndarray:
    lost = np.zeros(n, bool)
    for a, b in spans:
        lost[a:b] = True
    return lost


def test_stretches_after_a_loss_are_judged_by_the_tag_sightings_in_them():
    traj = _traj(_path(), _lost((0, 5), (40, 50), (70, 75)))
    stretches = relocalized_stretches(traj, np.arange(100))
    # the first tracked stretch started the map: not a relocalisation
    assert stretches == [Stretch(50, 69), Stretch(75, 99)]
    # sightings at 10 (the map's own stretch); 52-64 in the first relocalised stretch, one of
    # them an IPPE flip 40 cm off; 80 and 84 in the second (too few to judge it by)
    frames = np.array([10, 52, 56, 60, 64, 80, 84])
    residual = np.array([0.3, 0.04, 0.035, 0.40, 0.045, 0.01, 0.01])
    checks, unsighted = judge_by_tag(stretches, frames, residual, limit_m=0.03)
    assert unsighted == [Stretch(75, 99)]
    (check,) = checks
    assert (check.stretch, check.verdict, check.by) == (Stretch(50, 69), "disagrees", "tag")
    assert abs(check.distance_m - 0.0425) < 1e-12  # the median: the flip does not decide
    checks, _ = judge_by_tag(stretches, frames, residual, limit_m=0.05)
    assert checks[0].verdict == "agrees"


def test_frames_not_fed_are_no_loss():
    fed = np.concatenate([np.arange(0, 40), np.arange(50, 100)])  # 40-49: a sync phase
    traj = _traj(_path(), _lost((0, 5), (40, 50), (70, 75)))
    assert relocalized_stretches(traj, fed) == [Stretch(75, 99)]


def test_a_stretch_where_the_runs_disagree_is_marked_lost_and_one_where_they_agree_kept():
    lost = _lost((40, 50), (70, 75))
    kept_xyz = _path()
    kept_xyz[75:] += [0.3, 0.0, 0.0]  # relocalised 30 cm off
    kept = _traj(kept_xyz, lost)
    rng = np.random.default_rng(0)
    # the other run: the true path in its own frame (scaled, turned, moved), 5 mm noise
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    other_xyz = (0.5 * (_path() + rng.normal(0, 0.005, (100, 3)))) @ R.T + [1.0, 2.0, 0.0]
    other = _traj(other_xyz, _lost((40, 52)))
    stretches = [Stretch(50, 69), Stretch(75, 99)]
    checks = compare_stretches(kept, other, stretches, with_scale=True, limit_m=0.03)
    assert [(c.verdict, c.by) for c in checks] == [
        ("agrees", "second run"),
        ("disagrees", "second run"),
    ]
    assert checks[0].distance_m < 0.02 and 0.25 < checks[1].distance_m < 0.35
    out = drop_stretches(kept, [c.stretch for c in checks if c.verdict == "disagrees"])
    assert out.lost[75:].all() and np.isnan(out.T_wc[75:]).all() and (out.state[75:] == 4).all()
    assert np.array_equal(out.lost[:75], kept.lost[:75])
    assert np.array_equal(out.T_wc[:40], kept.T_wc[:40])


def test_a_stretch_the_other_run_did_not_track_is_unconfirmed():
    kept = _traj(_path(), _lost((40, 50)))
    other = _traj(_path(), _lost((40, 90)))
    (check,) = compare_stretches(kept, other, [Stretch(50, 99)], with_scale=False, limit_m=0.03)
    assert (check.verdict, check.by, check.distance_m) == ("unconfirmed", "nothing", None)
