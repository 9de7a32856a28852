"""The built-in trainers learn, on synthetic exports whose answer only the tactile shows
(synth.datasets): each model is compared with the same model trained with the tactile
input zeroed. Seeded; the margins hold with room (see docs/training.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from server.trainers import contrastive as ct
from server.trainers import dataset as ds
from server.trainers import diffusion as df
from server.trainers import policy as po
from server.trainers import pretrain as pt
from server.trainers.runs import RunReporter
from synth.datasets import QUADRANTS, TINY_POLICY, TINY_VIT

HOLD, FRAMES, EPISODES = 12, 24, 16


def _train(trainer, dataset: Path, out: Path, **values):
    (out / "checkpoints").mkdir(parents=True)
    cfg = trainer.validate_config(values)
    reporter = RunReporter(out)
    try:
        message = trainer.run(dataset, cfg, out, reporter)
    finally:
        reporter.close()
    return cfg, message


def _one_frame_per_future(labels: np.ndarray, frames_per_episode: int) -> np.ndarray:
    """A frame for every (colour, quadrant) pair, none the last of its episode: 16 steps
    whose futures all differ."""
    picks = []
    for colour in range(4):
        for quadrant in range(QUADRANTS):
            (idx,) = np.nonzero((labels[:, 0] == colour) & (labels[:, 1] == quadrant))
            idx = idx[(idx + 1) % frames_per_episode != 0]
            picks.append(idx[-1])
    return np.array(picks)


def test_pretrain_retrieves_the_future_frame_with_tactile(tmp_path, pretrain_export):
    path, labels = pretrain_export
    common = dict(vit=TINY_VIT, batch_size=32, max_steps=500, learning_rate=2e-3,
                  mask_ratio=0.25, log_every=50, device="cpu")  # fmt: skip
    _, message = _train(pt.TRAINER, path, tmp_path / "tactile", **common)
    _train(pt.TRAINER, path, tmp_path / "zeroed", **common, zero_tactile=True)
    assert "top-1 retrieval" in message
    steps = _one_frame_per_future(labels, 24)
    with ds.open_pretrain(path) as buffer:
        with_tactile, _ = ct.load_model(tmp_path / "tactile" / pt.PRETRAIN_MODEL)
        zeroed, _ = ct.load_model(tmp_path / "zeroed" / pt.PRETRAIN_MODEL)
        acc = ct.retrieval_top1(with_tactile, buffer, steps, steps + 1)
        acc_zeroed = ct.retrieval_top1(zeroed, buffer, steps, steps + 1, zero_tactile=True)
    chance = 1 / len(steps)
    # without the tactile only the colour is known: at best 1 in 4 right
    assert acc_zeroed <= 0.25 + 1e-6
    # seeds 0-3 gave 0.81, 0.50, 0.75, 0.88 (zeroed: 0.19-0.25); this test runs seed 0
    assert acc >= 0.4 > 6 * chance, (acc, acc_zeroed)
    assert acc >= acc_zeroed + 0.2
    # the policy loads the tactile encoder it saved
    (left, right) = ct.load_tactile_encoders(tmp_path / "tactile" / pt.TACTILE_ENCODER)
    assert left is right and left.cfg.width == TINY_VIT["width"]


POLICY_CONFIG = dict(**TINY_POLICY, max_steps=600, device="cpu")


# Two fixtures, so that each test's setup trains at most one policy (pytest-timeout).
@pytest.fixture(scope="module")
def tactile_policy(tmp_path_factory, umi_export) -> Path:
    out = tmp_path_factory.mktemp("policy") / "tactile"
    _train(po.TRAINER, umi_export, out, **POLICY_CONFIG)
    return out / po.POLICY_FILE


@pytest.fixture(scope="module")
def zeroed_policy(tmp_path_factory, umi_export) -> Path:
    out = tmp_path_factory.mktemp("policy") / "zeroed"
    _train(po.TRAINER, umi_export, out, **POLICY_CONFIG, zero_tactile=True)
    return out / po.POLICY_FILE


def _chunks_at_last_still_frame(checkpoint: Path, dataset: Path):
    """Sampled and demonstrated action chunks where the motion is about to start."""
    predictor = df.Predictor(checkpoint, seed=1)
    cfg = predictor.policy.cfg
    with ds.open_umi(dataset) as buffer:
        w = df.windows(buffer, cfg)
        mats = df.poses.pose_matrices(buffer.array(ds.EEF_POS), buffer.array(ds.EEF_ROT))
        _, actions = df.lowdim_and_actions(mats, buffer.array(ds.GRIPPER_WIDTH), w)
        t = np.arange(EPISODES) * FRAMES + HOLD - 1
        obs = w.obs[t]
        images = [buffer.images(k, obs.reshape(-1)).reshape(*obs.shape, 32, 32, 3)
                  for k in ds.IMAGE_KEYS]  # fmt: skip
        pos, rot = buffer.array(ds.EEF_POS)[obs], buffer.array(ds.EEF_ROT)[obs]
        width = buffer.array(ds.GRIPPER_WIDTH)[obs]
        sampled = predictor.relative_chunk(*images, pos, rot, width)
    return sampled, actions[t], actions.mean(axis=0)


def test_policy_follows_the_demonstrations_far_better_than_the_mean(tactile_policy, umi_export):
    sampled, demo, mean = _chunks_at_last_still_frame(tactile_policy, umi_export)
    err = np.abs(sampled[..., :3] - demo[..., :3]).mean()
    err_mean = np.abs(mean[None, :, :3] - demo[..., :3]).mean()
    assert err < 0.5 * err_mean, (err, err_mean)
    # the gripper width and the 6-D rotation follow too (they stay put in this task)
    assert np.abs(sampled[..., 3:] - demo[..., 3:]).mean() < 0.05


def test_policy_needs_the_tactile_input(tactile_policy, zeroed_policy, umi_export):
    errors = {}
    for name, checkpoint in (("tactile", tactile_policy), ("zeroed", zeroed_policy)):
        sampled, demo, _ = _chunks_at_last_still_frame(checkpoint, umi_export)
        errors[name] = np.abs(sampled[..., :3] - demo[..., :3]).mean()
    assert errors["tactile"] < 0.5 * errors["zeroed"], errors


def test_policy_serve_answers_with_an_action_chunk_and_timestamps(tactile_policy, umi_export):
    import base64
    import subprocess
    import sys

    import httpx
    import simplejpeg

    from synth.live import free_port

    checkpoint = tactile_policy
    port = free_port()
    cmd = [sys.executable, "-m", "server.cli", "policy", "serve", str(checkpoint),
           "--port", str(port)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    url = f"http://127.0.0.1:{port}"
    try:
        info = _wait_for_info(url, proc)
        assert info["obs_horizon"] == 2 and info["action_horizon"] == 16
        with ds.open_umi(umi_export) as buffer:
            frames = [HOLD - 2, HOLD - 1]  # episode 0 (direction 0) about to move

            def jpeg(key: str, i: int) -> str:
                image = np.ascontiguousarray(buffer.images(key, [i])[0])
                return base64.b64encode(simplejpeg.encode_jpeg(image, 95)).decode()

            pos, rot = buffer.array(ds.EEF_POS), buffer.array(ds.EEF_ROT)
            width = buffer.array(ds.GRIPPER_WIDTH)
            observations = [
                {
                    "timestamp": 100.0 + 0.1 * k,
                    "eef_pos": pos[i].tolist(),
                    "eef_rot_axis_angle": rot[i].tolist(),
                    "gripper_width": float(width[i, 0]),
                    **{key: jpeg(key, i) for key in ds.IMAGE_KEYS},
                }
                for k, i in enumerate(frames)
            ]
            moved = pos[FRAMES - 1] - pos[HOLD - 1]  # the chunk ends with the episode
        r = httpx.post(f"{url}/act", json={"observations": observations}, timeout=60)
        assert r.status_code == 200, r.text
        chunk = r.json()
        assert len(chunk["timestamps"]) == 16
        assert np.allclose(np.diff(chunk["timestamps"]), 0.1)
        assert chunk["timestamps"][0] == pytest.approx(100.1)
        predicted = np.array(chunk["eef_pos"][-1]) - pos[HOLD - 1]
        # absolute targets: it moves the demonstrated way, 12 steps of 1 cm
        assert np.linalg.norm(predicted - moved) < 0.5 * np.linalg.norm(moved)
        bad = httpx.post(f"{url}/act", json={"observations": [{**observations[0],
                         "camera0_rgb": "not jpeg"}]}, timeout=60)  # fmt: skip
        assert bad.status_code == 422 and "camera0_rgb" in bad.text
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def _wait_for_info(url: str, proc) -> dict:
    import time

    import httpx

    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"policy serve exited: {proc.stderr.read().decode()[-2000:]}")
        try:
            return httpx.get(f"{url}/info", timeout=5).json()
        except httpx.TransportError:
            time.sleep(0.3)
    raise AssertionError("policy serve did not come up")
