"""The diffusion policy's model, training loop and inference (server.trainers.policy)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel
from torch import nn

from server.trainers import dataset as ds
from server.trainers import poses
from server.trainers.config import VitConfig
from server.trainers.plugin import Reporter, RunCancelled, TrainerError
from server.trainers.policy import ACTION_DIM, LOWDIM, POLICY_FILE, PolicyConfig
from server.trainers.torchutil import (
    augment,
    check_finite,
    load_safetensors,
    pick_device,
    save_safetensors,
    to_tensor,
)
from server.trainers.unet1d import ConditionalUnet1D
from server.trainers.vit import VisionTransformer, build_vit


class Normalizer(nn.Module):
    """Per-dimension affine map of the training range onto [-1, 1]."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("offset", torch.zeros(dim))

    def fit(self, x: np.ndarray) -> Normalizer:
        lo, hi = x.min(axis=0), x.max(axis=0)
        varies = hi - lo > 1e-6
        scale = np.where(varies, 2.0 / np.where(varies, hi - lo, 1.0), 1.0)
        offset = np.where(varies, -1.0 - lo * scale, -lo)  # a constant maps to 0
        self.scale.copy_(torch.from_numpy(scale).float())
        self.offset.copy_(torch.from_numpy(offset).float())
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.offset

    def inverse(self, y: torch.Tensor) -> torch.Tensor:
        return (y - self.offset) / self.scale


class ObservationEncoder(nn.Module):
    def __init__(self, image: VisionTransformer, tactile: list[VisionTransformer]) -> None:
        super().__init__()
        self.image = image
        self.tactile = nn.ModuleList(tactile[:1] if tactile[0] is tactile[-1] else tactile)
        self.size = image.cfg.image_size
        self.tactile_size = tactile[0].cfg.image_size
        self.dim = image.cfg.output_dim + 2 * tactile[0].cfg.output_dim + LOWDIM

    def forward(self, rgb, left, right, lowdim) -> torch.Tensor:
        """(B, To, 3, H, W) x3, (B, To, LOWDIM) normalised -> (B, To * dim)."""
        b, t = rgb.shape[:2]
        flat = [x.flatten(0, 1) for x in (rgb, left, right)]
        feats = [
            self.image(flat[0]),
            self.tactile[0](flat[1]),
            self.tactile[-1](flat[2]),
        ]
        feats = torch.cat([f.view(b, t, -1) for f in feats] + [lowdim], dim=-1)
        return feats.flatten(1)


class DiffusionPolicy(nn.Module):
    def __init__(self, cfg: PolicyConfig, encoder: ObservationEncoder) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = encoder
        self.net = ConditionalUnet1D(
            ACTION_DIM, encoder.dim * cfg.obs_horizon, cfg.down_dims, cfg.step_embed_dim
        )
        self.obs_norm = Normalizer(LOWDIM)
        self.action_norm = Normalizer(ACTION_DIM)

    def schedulers(self):
        from diffusers import DDIMScheduler, DDPMScheduler

        kw = dict(
            num_train_timesteps=self.cfg.train_timesteps,
            beta_schedule="squaredcos_cap_v2",
            clip_sample=True,
            prediction_type=self.cfg.prediction_type,
        )
        return DDPMScheduler(**kw), DDIMScheduler(**kw)

    def condition(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.encoder(obs["rgb"], obs["left"], obs["right"], self.obs_norm(obs["lowdim"]))

    def loss(self, obs: dict[str, torch.Tensor], actions: torch.Tensor, ddpm) -> torch.Tensor:
        cond = self.condition(obs)
        target = self.action_norm(actions)
        noise = torch.randn_like(target)
        steps = torch.randint(0, ddpm.config.num_train_timesteps, (target.shape[0],))
        noisy = ddpm.add_noise(target, noise, steps)
        wanted = noise if self.cfg.prediction_type == "epsilon" else target
        return F.mse_loss(self.net(noisy, steps.to(target.device), cond), wanted)

    @torch.no_grad()
    def sample(self, obs: dict[str, torch.Tensor], ddim, generator=None) -> torch.Tensor:
        """Action chunks (B, Ta, ACTION_DIM) in the relative representation."""
        cond = self.condition(obs)
        shape = (cond.shape[0], self.cfg.action_horizon, ACTION_DIM)
        x = torch.randn(shape, generator=generator).to(cond.device)
        ddim.set_timesteps(self.cfg.inference_steps)
        for t in ddim.timesteps:
            x = ddim.step(self.net(x, t, cond), t, x).prev_sample
        return self.action_norm.inverse(x)


@dataclass
class Windows:
    """Training windows of a UMI export: observation and action frame indices per sample."""

    obs: np.ndarray  # (S, To)
    act: np.ndarray  # (S, Ta)


def windows(buffer: ds.ReplayBuffer, cfg: PolicyConfig) -> Windows:
    """For every frame t: obs at t - (To-1-j)*stride, actions at t + k*stride, clamped to the
    episode (UMI pads with the first/last frame)."""
    t = np.arange(buffer.n_frames)
    ep = buffer.episodes.episode_of(t)
    start, end = buffer.episodes.starts[ep], buffer.episodes.ends[ep] - 1
    s = cfg.stride
    obs = t[:, None] - (cfg.obs_horizon - 1 - np.arange(cfg.obs_horizon))[None] * s
    act = t[:, None] + np.arange(cfg.action_horizon)[None] * s
    return Windows(np.maximum(obs, start[:, None]), np.minimum(act, end[:, None]))


def lowdim_and_actions(
    mats: np.ndarray, width: np.ndarray, w: Windows
) -> tuple[np.ndarray, np.ndarray]:
    """(S, To, 10) observations and (S, Ta, 10) actions, relative to each window's current
    pose (the last observation)."""
    base = mats[w.obs[:, -1]]
    inv = np.linalg.inv(base)[:, None]
    obs = np.concatenate([poses.to_pose9(inv @ mats[w.obs]), width[w.obs]], axis=-1)
    act = np.concatenate([poses.to_pose9(inv @ mats[w.act]), width[w.act]], axis=-1)
    return obs.astype(np.float32), act.astype(np.float32)


def build_encoder(cfg: PolicyConfig) -> ObservationEncoder:
    image = build_vit(cfg.vit, cfg.clip_weights, cfg.vit.quick_gelu)
    if cfg.tactile_encoder is not None:
        from server.trainers.contrastive import load_tactile_encoders

        if not Path(cfg.tactile_encoder).is_file():
            raise TrainerError(f"tactile encoder file not found: {cfg.tactile_encoder}")
        tactile = load_tactile_encoders(cfg.tactile_encoder)
    else:
        enc = build_vit(image.cfg, cfg.clip_weights, image.cfg.quick_gelu)
        tactile = [enc, enc]
    image.requires_grad_(cfg.image_trainable)
    for enc in tactile:
        enc.requires_grad_(cfg.tactile_trainable)
    return ObservationEncoder(image, tactile)


class ObsLoader:
    def __init__(self, buffer: ds.ReplayBuffer, encoder: ObservationEncoder, cfg, device):
        self.buffer, self.encoder, self.cfg, self.device = buffer, encoder, cfg, device

    def images(self, key: str, frames: np.ndarray, size: int, train: bool, gen) -> torch.Tensor:
        flat = frames.reshape(-1)
        uniq, inverse = np.unique(flat, return_inverse=True)
        x = to_tensor(self.buffer.images(key, uniq)[inverse], size, self.device)
        if train:
            x = augment(x, self.cfg.augment, gen)
        return x.view(*frames.shape, *x.shape[1:])

    def batch(self, obs_frames: np.ndarray, lowdim: np.ndarray, train: bool, gen=None) -> dict:
        e = self.encoder
        out = {
            "rgb": self.images(ds.RGB, obs_frames, e.size, train, gen),
            "left": self.images(ds.LEFT_TACTILE, obs_frames, e.tactile_size, train, gen),
            "right": self.images(ds.RIGHT_TACTILE, obs_frames, e.tactile_size, train, gen),
            "lowdim": torch.from_numpy(lowdim).to(self.device),
        }
        if self.cfg.zero_tactile:
            out["left"], out["right"] = (
                torch.zeros_like(out["left"]),
                torch.zeros_like(out["right"]),
            )
        return out


def train(dataset: Path, cfg: PolicyConfig, out: Path, reporter: Reporter) -> str:
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    device = pick_device(cfg.device)
    with ds.open_umi(dataset) as buffer:
        w = windows(buffer, cfg)
        mats = poses.pose_matrices(buffer.array(ds.EEF_POS), buffer.array(ds.EEF_ROT))
        lowdim, actions = lowdim_and_actions(mats, buffer.array(ds.GRIPPER_WIDTH), w)
        if buffer.preload(ds.IMAGE_KEYS, cfg.preload_mb << 20):
            reporter.log("images decoded into memory")
        policy = DiffusionPolicy(cfg, build_encoder(cfg)).to(device)
        policy.obs_norm.fit(lowdim.reshape(-1, LOWDIM))
        policy.action_norm.fit(actions.reshape(-1, ACTION_DIM))
        ddpm, _ = policy.schedulers()
        enc_params = [p for p in policy.encoder.parameters() if p.requires_grad]
        groups = [{"params": list(policy.net.parameters()), "lr": cfg.learning_rate}]
        if enc_params:
            groups.append({"params": enc_params, "lr": cfg.encoder_learning_rate})
        opt = torch.optim.AdamW(groups, weight_decay=cfg.weight_decay, foreach=True)
        loader = ObsLoader(buffer, policy.encoder, cfg, device)
        n = len(w.obs)
        batch = min(cfg.batch_size, n)
        per_epoch = max(1, n // batch)
        total = cfg.max_steps or max(1, round(cfg.epochs * per_epoch))
        reporter.log(
            f"policy: {n} windows (obs {cfg.obs_horizon}, actions {cfg.action_horizon} every "
            f"{cfg.stride} frames), batch {batch}, {total} steps on {device}"
        )
        order = rng.permutation(n)
        ckpt = out / "checkpoints" / "last.safetensors"
        for step in range(1, total + 1):
            if reporter.cancelled():
                save(ckpt, policy, step - 1)
                raise RunCancelled(f"cancelled at step {step - 1}; last checkpoint kept")
            pos = ((step - 1) % per_epoch) * batch
            if pos == 0 and step > 1:
                order = rng.permutation(n)
            pick = order[pos : pos + batch]
            policy.train()
            obs = loader.batch(w.obs[pick], lowdim[pick], train=True, gen=gen)
            loss = policy.loss(obs, torch.from_numpy(actions[pick]).to(device), ddpm)
            value = check_finite(loss, step)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if step % cfg.log_every == 0 or step == total:
                reporter.metrics(step, loss=value)
                reporter.progress(step / total, f"step {step}/{total} loss {value:.4f}")
            if step % cfg.checkpoint_every == 0:
                save(ckpt, policy, step)
        save(ckpt, policy, total)
        save(out / POLICY_FILE, policy, total)
    return f"{total} steps, final loss {value:.4f}; policy {out / POLICY_FILE}"


def save(path: Path, policy: DiffusionPolicy, step: int) -> Path:
    enc = policy.encoder
    meta = {
        "trainer": "policy",
        "step": step,
        "config": policy.cfg.model_dump(mode="json"),
        "image_vit": enc.image.cfg.model_dump(),
        "tactile_vit": enc.tactile[0].cfg.model_dump(),
        "tactile_shared": len(enc.tactile) == 1,
    }
    return save_safetensors(path, policy.state_dict(), meta)


def load_policy(path: Path, device: str = "cpu") -> DiffusionPolicy:
    tensors, meta = load_safetensors(path)
    if meta.get("trainer") != "policy":
        raise TrainerError(f"{path} is not a policy checkpoint")
    cfg = PolicyConfig.model_validate({**meta["config"], "clip_weights": None,
                                       "tactile_encoder": None})  # fmt: skip
    image = VisionTransformer(VitConfig.model_validate(meta["image_vit"]))
    tac_cfg = VitConfig.model_validate(meta["tactile_vit"])
    tactile = [VisionTransformer(tac_cfg)]
    tactile = tactile * 2 if meta["tactile_shared"] else [tactile[0], VisionTransformer(tac_cfg)]
    policy = DiffusionPolicy(cfg, ObservationEncoder(image, tactile))
    policy.load_state_dict(tensors)
    return policy.to(device).eval()


class ActionChunk(BaseModel):
    """Absolute TCP targets and gripper widths, with the times they are for."""

    timestamps: list[float]
    eef_pos: list[list[float]]
    eef_rot_axis_angle: list[list[float]]
    gripper_width: list[float]
    inference_ms: float


class Predictor:
    """The robot-side loop's view of a policy: latest observations in, action chunk out."""

    def __init__(self, path: Path, device: str = "cpu", seed: int = 0) -> None:
        self.policy = load_policy(path, device)
        self.device = torch.device(device)
        _, self.ddim = self.policy.schedulers()
        self.gen = torch.Generator().manual_seed(seed)

    @property
    def obs_horizon(self) -> int:
        return self.policy.cfg.obs_horizon

    def relative_chunk(
        self, rgb, left, right, eef_pos, eef_rot, width, zero_tactile=False
    ) -> np.ndarray:
        """Batched: images (B, To, H, W, 3) uint8, poses (B, To, 3), width (B, To, 1) ->
        (B, Ta, 10) relative actions."""
        rgb, left, right = (np.asarray(x) for x in (rgb, left, right))
        b, t = rgb.shape[:2]
        mats = poses.pose_matrices(
            np.asarray(eef_pos).reshape(-1, 3), np.asarray(eef_rot).reshape(-1, 3)
        ).reshape(b, t, 4, 4)
        inv = np.linalg.inv(mats[:, -1])[:, None]
        low = np.concatenate([poses.to_pose9(inv @ mats), np.asarray(width).reshape(b, t, 1)], -1)
        enc = self.policy.encoder

        def images(x: np.ndarray, size: int) -> torch.Tensor:
            return to_tensor(x.reshape(-1, *x.shape[2:]), size, self.device).view(
                b, t, 3, size, size
            )

        obs = {
            "rgb": images(rgb, enc.size),
            "left": images(left, enc.tactile_size),
            "right": images(right, enc.tactile_size),
            "lowdim": torch.from_numpy(low.astype(np.float32)).to(self.device),
        }
        if zero_tactile or self.policy.cfg.zero_tactile:
            obs["left"], obs["right"] = (
                torch.zeros_like(obs["left"]),
                torch.zeros_like(obs["right"]),
            )
        return self.policy.sample(obs, self.ddim, self.gen).cpu().numpy()

    def act(self, rgb, left, right, eef_pos, eef_rot, width, timestamps) -> ActionChunk:
        """One robot's latest `obs_horizon` observations (oldest first) -> the chunk."""
        t0 = time.perf_counter()
        rel = self.relative_chunk(
            *(np.asarray(x)[None] for x in (rgb, left, right, eef_pos, eef_rot, width))
        )[0]
        base = poses.pose_matrices(np.asarray(eef_pos)[-1:], np.asarray(eef_rot)[-1:])[0]
        absolute = base @ poses.from_pose9(rel[:, :9])
        pos, rotvec = poses.matrices_to_pos_rotvec(absolute)
        step = 1.0 / self.policy.cfg.policy_hz
        t_last = float(np.asarray(timestamps)[-1])
        return ActionChunk(
            timestamps=[t_last + k * step for k in range(len(rel))],
            eef_pos=pos.tolist(),
            eef_rot_axis_angle=rotvec.tolist(),
            gripper_width=rel[:, 9].tolist(),
            inference_ms=(time.perf_counter() - t0) * 1e3,
        )
