"""--format umi --bimanual: two grippers recorded at once, paired as UMI pairs them, in
UMI's bimanual layout (robot0/robot1, camera0/camera1) with equal lengths; the refusals."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import av
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from server.exports import datasets
from server.exports.errors import ExportError
from server.exports.frames import episode_blocks
from server.exports.plan import ExportEpisode, load_session, plan_export
from server.exports.registry import get_format
from server.exports.run import export_sessions
from server.pipeline import derived
from server.pipeline.video import probe_chapters, session_gopro_files
from server.storage import DataRoot
from shared.manifest import write_atomic
from synth.bimanual import LEFT, LEFT_LOST, RIGHT, build_bimanual_pair
from synth.processed_session import copy_processed_session, true_width_m

from .conftest import OPTIONS
from .test_umi import _umi_image
from .umi_reader import load_into_memory, sample, sampler_indices

BIMANUAL = OPTIONS.model_copy(update={"bimanual": True})
SIDES = ("camera0", "camera1")


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    return build_bimanual_pair(tmp_path_factory.mktemp("bimanual"))


@pytest.fixture(scope="module")
def exported(pair, tmp_path_factory):
    right, left = pair
    out = tmp_path_factory.mktemp("bimanual-out") / "b.zarr.zip"
    # the left gripper's session first: robot0 is still the right one (UMI's rule)
    return export_sessions([left.session_dir, right.session_dir], "umi", out, options=BIMANUAL)


@pytest.fixture(scope="module")
def store(exported):
    return load_into_memory(exported.path)


def _tcp(session, frames: np.ndarray) -> np.ndarray:
    pos, rotvec = session.camera_pose(session.frame_t_s[frames])
    rot = Rotation.from_rotvec(rotvec)
    return np.concatenate([pos + rot.apply(OPTIONS.cam_to_tcp_m), rotvec], axis=1)


def _nearest_left_frames(right, left, right_frames: np.ndarray) -> np.ndarray:
    """The truth: the left GoPro frame nearest in time to each right frame."""
    t = right.synthetic.true_session_ns(right.frame_t_s[right_frames])
    lt = left.synthetic.true_session_ns(left.frame_t_s)
    return np.abs(lt[None, :] - t[:, None]).argmin(axis=1)


def test_keys_shapes_and_equal_lengths(store):
    data, ends = store["data"], store["meta"]["episode_ends"][:]
    n = int(ends[-1])
    want = {}
    for r in ("robot0", "robot1"):
        want |= {
            f"{r}_eef_pos": ((n, 3), np.float32),
            f"{r}_eef_rot_axis_angle": ((n, 3), np.float32),
            f"{r}_gripper_width": ((n, 1), np.float32),
            f"{r}_demo_start_pose": ((n, 6), np.float64),
            f"{r}_demo_end_pose": ((n, 6), np.float64),
        }
    for c in SIDES:
        want |= {
            f"{c}_rgb": ((n, 96, 96, 3), np.uint8),
            f"{c}_left_tactile": ((n, 64, 64, 3), np.uint8),
            f"{c}_right_tactile": ((n, 64, 64, 3), np.uint8),
        }
    assert {k: (a.shape, a.dtype) for k, a in data.arrays()} == want
    assert len(ends) == 3  # demo 1, and demo 2 cut in two where the left gripper was lost
    for c in SIDES:
        assert data[f"{c}_rgb"].chunks == (1, 96, 96, 3)
        assert data[f"{c}_rgb"][n - 1].max() > 0  # the last chunk was written


def test_robot0_is_the_right_gripper_and_robot1_the_left_at_the_matched_times(
    store, exported, pair
):
    right, left = pair
    prov = exported.provenance
    assert prov.bimanual["robot0_device"] == RIGHT and prov.bimanual["robot1_device"] == LEFT
    assert "right-to-left" in prov.bimanual["order"]
    data = store["data"]
    right_frames = np.concatenate(
        [np.arange(e.first_gopro_frame, e.first_gopro_frame + e.frames) for e in prov.episodes]
    )
    assert {e.session_id for e in prov.episodes} == {right.session_id}
    left_frames = _nearest_left_frames(right, left, right_frames)
    for robot, session, frames in (("robot0", right, right_frames), ("robot1", left, left_frames)):
        tcp = _tcp(session, frames)
        assert np.abs(data[f"{robot}_eef_pos"][:] - tcp[:, :3]).max() < 1e-5, robot
        got = Rotation.from_rotvec(data[f"{robot}_eef_rot_axis_angle"][:])
        assert (got.inv() * Rotation.from_rotvec(tcp[:, 3:])).magnitude().max() < 1e-5
    assert not np.isin(left_frames, LEFT_LOST).any()  # a lost left frame is no step
    assert (data["robot1_eef_pos"][:, 0] < 0).all() and (data["robot0_eef_pos"][:, 0] > 0).all()
    # the left gripper's widths, at its own frames
    width = data["robot1_gripper_width"][:, 0]
    assert np.abs(width - true_width_m(left.frame_t_s[left_frames])).max() < 1e-3
    firsts = [e["robot1_first_gopro_frame"] for e in prov.bimanual["episodes"]]
    ends = np.concatenate([[0], store["meta"]["episode_ends"][:-1]])
    assert firsts == list(left_frames[ends])


def test_demo_start_and_end_poses_are_the_demo_s_first_and_last_joint_steps(store, pair):
    right, left = pair
    data, ends = store["data"], store["meta"]["episode_ends"][:]
    start, end = data["robot1_demo_start_pose"][:], data["robot1_demo_end_pose"][:]
    a = int(ends[0])  # the second demo's two runs share theirs (UMI)
    assert np.array_equal(start[a], start[-1]) and np.array_equal(end[a], end[-1])
    assert not np.array_equal(start[0], start[a])
    assert np.abs(start[a, :3] - data["robot1_eef_pos"][a]).max() < 1e-5
    assert np.abs(end[-1, :3] - data["robot1_eef_pos"][-1]).max() < 1e-5
    assert np.abs(start[0, :3] - data["robot1_eef_pos"][0]).max() < 1e-5
    assert np.abs(end[0, :3] - data["robot1_eef_pos"][a - 1]).max() < 1e-5


def test_unpaired_episodes_are_reported(exported, pair):
    right, left = pair
    left_out = exported.provenance.left_out
    assert any(x.startswith(f"{right.session_id} episode 2: unpaired") for x in left_out)
    assert any(x.startswith(f"{left.session_id} episode 2: unpaired") for x in left_out)
    pairs = exported.provenance.bimanual["pairs"]
    assert [(p["robot0"].split()[-1], p["robot1"].split()[-1], p["episodes"]) for p in pairs] == [
        ("0", "0", 1),
        ("1", "1", 2),
    ]
    assert all(p["max_match_dt_ms"] < 0.5e3 / 59.94 for p in pairs)


def test_camera1_holds_the_left_gopro_s_frames_and_samples_as_umi_does(store, exported, pair):
    right, left = pair
    data, ends = store["data"], store["meta"]["episode_ends"][:]
    firsts = [e["robot1_first_gopro_frame"] for e in exported.provenance.bimanual["episodes"]]
    steps = {0: firsts[0], int(ends[0]) - 1: firsts[0] + int(ends[0]) - 1}  # demo 1, chapter 0
    chapters = probe_chapters(session_gopro_files(left.session_dir / "raw"))
    wanted = {f + d for f in steps.values() for d in (-1, 0, 1)}
    with av.open(str(chapters[0].path)) as c:
        frames = {i: _umi_image(f.to_ndarray(format="rgb24"), 96).astype(int)
                  for i, f in enumerate(c.decode(video=0)) if i in wanted}  # fmt: skip
    for step, frame in steps.items():
        got = data["camera1_rgb"][step].astype(int)
        assert np.abs(got - frames[frame]).mean() < 2.0
        for neighbour in (frame - 1, frame + 1):  # the ramp: a frame off is another picture
            assert np.abs(got - frames[neighbour]).mean() > 4.0
        other = np.abs(data["camera0_rgb"][step].astype(int) - frames[frame]).mean()
        assert other > 4.0  # camera0 is the right GoPro's
    current, start, end = sampler_indices(ends)[len(sampler_indices(ends)) // 2]
    s = sample(store, current, start, end)
    assert s["action"].shape == (16, 7)
    assert data["camera1_rgb"][current - 3 : current + 1 : 3].shape == (2, 96, 96, 3)


def test_robot0_can_be_named(pair):
    right, left = pair
    options = BIMANUAL.model_copy(update={"robot0": LEFT})
    plan = plan_export([right.session_dir, left.session_dir], get_format("umi"), None, options)
    assert plan.bimanual["robot0_device"] == LEFT and plan.bimanual["order"].startswith("given")
    assert {e.session.session_id for e in plan.episodes} == {left.session_id}
    assert {e.partner.session.session_id for e in plan.episodes} == {right.session_id}
    assert all(len(e) == len(e.partner) for e in plan.episodes)
    by_session = BIMANUAL.model_copy(update={"robot0": left.session_id})
    plan = plan_export([right.session_dir, left.session_dir], get_format("umi"), None, by_session)
    assert plan.bimanual["robot0_device"] == LEFT
    with pytest.raises(ExportError, match="--robot0 pi-nope: not one of the devices"):
        plan_export(
            [right.session_dir, left.session_dir],
            get_format("umi"),
            None,
            BIMANUAL.model_copy(update={"robot0": "pi-nope"}),
        )


def _shift_clock(session, seconds: float) -> None:
    for path in (session.derived / "episodes").glob("*.frames.npz"):
        with np.load(path) as z:
            table = {k: z[k] for k in z.files}
        table["session_ns"] = table["session_ns"] + int(seconds * 1e9)
        buf = io.BytesIO()
        np.savez(buf, **table)
        write_atomic(path, buf.getvalue())


def test_refused_without_overlap(pair, tmp_path):
    right, left = pair
    later = copy_processed_session(left, tmp_path / "root")
    _shift_clock(later, 3600.0)  # recorded an hour later (or a Pi clock an hour off)
    with pytest.raises(ExportError, match=f"no episode of {RIGHT} overlaps one of {LEFT}"):
        plan_export([right.session_dir, later.session_dir], get_format("umi"), None, BIMANUAL)


def test_refused_without_the_table_tag_frame(pair, tmp_path):
    right, left = pair
    untagged = copy_processed_session(left, tmp_path / "root")
    copy_processed_session(right, tmp_path / "root")
    slam = json.loads((untagged.derived / derived.SLAM_JSON).read_text())
    slam["world_frame"] = "slam"
    (untagged.derived / derived.SLAM_JSON).write_text(json.dumps(slam))
    run = subprocess.run(
        [sys.executable, "-m", "server.cli", "export", "--data", str(tmp_path / "root"),
         "--format", "umi", "--bimanual", "--out", str(tmp_path / "d.zarr.zip"),
         untagged.session_id, right.session_id],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert run.returncode == 1, run.stderr
    assert "world frame is slam, not the table tag's" in run.stderr, run.stderr
    assert not (tmp_path / "d.zarr.zip").exists()


def test_refused_with_one_gripper_another_format_or_as_a_named_dataset(pair, tmp_path):
    right, _ = pair
    with pytest.raises(ExportError, match="exactly two grippers"):
        plan_export([right.session_dir], get_format("umi"), None, BIMANUAL)
    with pytest.raises(ExportError, match="for --format umi only"):
        plan_export([right.session_dir], get_format("lerobot"), None, BIMANUAL)
    root = DataRoot(tmp_path / "root").init()
    with pytest.raises(ExportError, match="a named dataset is single-gripper"):
        datasets.create(root, "fold", "umi", "fold the cloth", None, None, BIMANUAL)


def test_a_repeated_or_skipped_camera1_frame_starts_a_new_block(pair, tmp_path):
    right, _ = pair
    s = load_session(right.session_dir, ("slam",))
    frames = np.concatenate([np.arange(480, 490), [489], np.arange(490, 500), [502, 503]])
    e = ExportEpisode(s, 0, frames, right.frame_t_s[frames], {}, {}, 0)
    blocks = episode_blocks(e, {}, tmp_path, 0, [])
    assert [b.count for b in blocks] == [10, 11, 2]
    starts = [b.start_s for b in blocks]
    assert np.allclose(starts, right.frame_t_s[[480, 489, 502]] - s.chapters[0].start_s)
