"""The pre-training model and loop of the `pretrain` trainer (server.trainers.pretrain).

Step k: V_k = phi_V(current GoPro image with patches masked), T_k = phi_T(both tactile
images at k); one linear layer maps [V_k, T_k] to the CLIP space: F_k. The target is
V_{k+1} = phi_V(the full future image). Loss: the symmetric CLIP loss with a learnable
temperature. phi_V is frozen (CLIP ViT-B/16 from a local file by default); phi_T trains
(CLIP-initialised when weights are given). The future frame of step k is the export's
`future_index[k]`, or k + `future_offset` in the same episode when that is set.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from server.trainers import dataset as ds
from server.trainers.config import VitConfig
from server.trainers.plugin import DatasetRefused, Reporter, RunCancelled
from server.trainers.pretrain import PRETRAIN_MODEL, TACTILE_ENCODER, PretrainConfig
from server.trainers.torchutil import (
    augment,
    check_finite,
    load_safetensors,
    pick_device,
    prefixed,
    save_safetensors,
    to_tensor,
    unprefixed,
)
from server.trainers.vit import VisionTransformer, build_vit, random_keep


class VisuoTactileContrast(nn.Module):
    """phi_V (frozen), phi_T (one per finger or shared), the fusion layer, the temperature."""

    def __init__(self, image: VisionTransformer, tactile: list[VisionTransformer]) -> None:
        super().__init__()
        self.image = image.requires_grad_(False).eval()
        self.tactile = nn.ModuleList(tactile)
        d_img, d_tac = image.cfg.output_dim, tactile[0].cfg.output_dim
        self.fuse = nn.Linear(d_img + 2 * d_tac, d_img)
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1 / 0.07)))

    def train(self, mode: bool = True) -> VisuoTactileContrast:
        super().train(mode)
        self.image.eval()  # frozen: no dropout/norm statistics to change
        return self

    def tactile_features(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        enc_l = self.tactile[0]
        enc_r = self.tactile[-1]
        return torch.cat([enc_l(left), enc_r(right)], dim=-1)

    def fused(self, masked_image_features: torch.Tensor, left, right) -> torch.Tensor:
        f = self.fuse(torch.cat([masked_image_features, self.tactile_features(left, right)], -1))
        return F.normalize(f, dim=-1)

    @torch.no_grad()
    def target(self, future_images: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.image(future_images), dim=-1)


def clip_loss(f: torch.Tensor, v: torch.Tensor, logit_scale: torch.Tensor) -> torch.Tensor:
    logits = logit_scale.clamp(max=math.log(100)).exp() * f @ v.t()
    labels = torch.arange(f.shape[0], device=f.device)
    return (F.cross_entropy(logits, labels) + F.cross_entropy(logits.t(), labels)) / 2


def top1(f: torch.Tensor, v: torch.Tensor) -> float:
    """Share of rows whose most similar target is their own (retrieval among the batch)."""
    hits = (f @ v.t()).argmax(dim=1) == torch.arange(f.shape[0], device=f.device)
    return float(hits.float().mean())


def build_model(cfg: PretrainConfig) -> VisuoTactileContrast:
    image = build_vit(cfg.vit, cfg.clip_weights, cfg.vit.quick_gelu)
    n_tactile = 1 if cfg.tactile_weights == "shared" else 2
    init = cfg.clip_weights if cfg.tactile_from_clip else None
    vit_cfg = image.cfg
    tactile = [build_vit(vit_cfg, init, vit_cfg.quick_gelu) for _ in range(n_tactile)]
    return VisuoTactileContrast(image, tactile)


def training_pairs(buffer: ds.ReplayBuffer, offset: int | None) -> tuple[np.ndarray, np.ndarray]:
    """(current frames, future frames) for every step whose future lies later in its episode."""
    frames = np.arange(buffer.n_frames)
    episode = buffer.episodes.episode_of(frames)
    ends = buffer.episodes.ends[episode]
    future = frames + offset if offset is not None else buffer.array(ds.FUTURE_INDEX).astype(int)
    ok = (future > frames) & (future < ends)
    if not ok.any():
        raise DatasetRefused(f"{buffer.path}: no step has a future frame in its episode")
    return frames[ok], future[ok]


class Batches:
    """Decoded, augmented input tensors for a set of steps."""

    def __init__(self, buffer: ds.ReplayBuffer, model: VisuoTactileContrast, cfg, device):
        self.buffer, self.model, self.cfg, self.device = buffer, model, cfg, device
        self.size = model.image.cfg.image_size
        self.cache = torch.zeros(buffer.n_frames, model.image.cfg.output_dim, device=device)
        self.cached = torch.zeros(buffer.n_frames, dtype=torch.bool)

    def images(self, key: str, frames: np.ndarray) -> torch.Tensor:
        order = np.argsort(frames)  # zarr reads sorted selections fastest
        imgs = self.buffer.images(key, frames[order])[np.argsort(order)]
        return to_tensor(imgs, self.size, self.device)

    def inputs(self, frames: np.ndarray, train: bool, gen: torch.Generator | None):
        rgb = self.images(ds.RGB, frames)
        left, right = self.images(ds.LEFT_TACTILE, frames), self.images(ds.RIGHT_TACTILE, frames)
        if train:
            rgb, left, right = (augment(x, self.cfg.augment, gen) for x in (rgb, left, right))
        if self.cfg.zero_tactile:
            left, right = torch.zeros_like(left), torch.zeros_like(right)
        return rgb, left, right

    def targets(self, future: np.ndarray) -> torch.Tensor:
        """phi_V of the full future images, computed once per frame."""
        idx = torch.from_numpy(future)
        todo = np.unique(future[~self.cached[idx].numpy()])
        if len(todo):
            with torch.autocast(self.device.type, enabled=self._amp(), dtype=torch.bfloat16):
                emb = self.model.target(self.images(ds.RGB, todo))
            self.cache[torch.from_numpy(todo).to(self.device)] = emb.float()
            self.cached[torch.from_numpy(todo)] = True
        return self.cache[idx.to(self.device)]

    def _amp(self) -> bool:
        return self.cfg.mixed_precision and self.device.type == "cuda"

    def fused(self, frames: np.ndarray, train: bool, gen=None) -> torch.Tensor:
        rgb, left, right = self.inputs(frames, train, gen)
        mask = self.cfg.mask_ratio if train else 0.0
        keep = random_keep(len(frames), self.model.image.n_patches, mask, self.device)
        with torch.autocast(self.device.type, enabled=self._amp(), dtype=torch.bfloat16):
            with torch.no_grad():
                v = self.model.image(rgb, keep if mask > 0 else None)
            return self.model.fused(v.float(), left, right).float()


@torch.no_grad()
def retrieval_top1(
    model: VisuoTactileContrast, buffer: ds.ReplayBuffer, current, future, zero_tactile=False
) -> float:
    """Top-1 retrieval of each step's true future frame among the futures of `current`."""
    cfg = PretrainConfig(vit=model.image.cfg, zero_tactile=zero_tactile, mask_ratio=0.0)
    batches = Batches(buffer, model.eval(), cfg, next(model.parameters()).device)
    f = batches.fused(np.asarray(current), train=False)
    return top1(f, batches.targets(np.asarray(future)))


def train(dataset: Path, cfg: PretrainConfig, out: Path, reporter: Reporter) -> str:
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    device = pick_device(cfg.device)
    with ds.open_pretrain(dataset) as buffer:
        current, future = training_pairs(buffer, cfg.future_offset)
        if buffer.preload(ds.IMAGE_KEYS, cfg.preload_mb << 20):
            reporter.log("images decoded into memory")
        model = build_model(cfg).to(device)
        batches = Batches(buffer, model, cfg, device)
        params = [p for p in model.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(
            params, lr=cfg.learning_rate, weight_decay=cfg.weight_decay, foreach=True
        )
        batch = min(cfg.batch_size, len(current))
        per_epoch = max(1, len(current) // batch)
        total = cfg.max_steps or max(1, round(cfg.epochs * per_epoch))
        reporter.log(
            f"pretrain: {len(current)} steps with a future frame, batch {batch}, {total} "
            f"optimiser steps on {device}; ViT {model.image.cfg.width}x{model.image.cfg.layers}"
        )
        order = rng.permutation(len(current))
        for step in range(1, total + 1):
            if reporter.cancelled():
                save(out / "checkpoints" / "last.safetensors", model, cfg, step - 1)
                raise RunCancelled(f"cancelled at step {step - 1}; last checkpoint kept")
            pos = ((step - 1) % per_epoch) * batch
            if pos == 0 and step > 1:
                order = rng.permutation(len(current))
            pick = order[pos : pos + batch]
            model.train()
            f = batches.fused(current[pick], train=True, gen=gen)
            v = batches.targets(future[pick])
            loss = clip_loss(f, v, model.logit_scale)
            value = check_finite(loss, step)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if step % cfg.log_every == 0 or step == total:
                temperature = float(1 / model.logit_scale.detach().exp())
                reporter.metrics(
                    step, loss=value, top1=top1(f.detach(), v), temperature=temperature
                )
                reporter.progress(step / total, f"step {step}/{total} loss {value:.4f}")
            if step % cfg.checkpoint_every == 0:
                save(out / "checkpoints" / "last.safetensors", model, cfg, step)
        save(out / "checkpoints" / "last.safetensors", model, cfg, total)
        save(out / PRETRAIN_MODEL, model, cfg, total)
        save_tactile_encoder(out / TACTILE_ENCODER, model, cfg)
        model.eval()
        n_eval = min(len(current), batch)
        with torch.no_grad():
            pick = rng.choice(len(current), n_eval, replace=False)
            acc = top1(batches.fused(current[pick], train=False), batches.targets(future[pick]))
        reporter.metrics(total, eval_top1=acc)
    return (
        f"{total} steps, final loss {value:.4f}; top-1 retrieval {acc:.2f} among {n_eval} "
        f"(chance {1 / n_eval:.2f}); tactile encoder {out / TACTILE_ENCODER}"
    )


def _meta(model: VisuoTactileContrast, cfg: PretrainConfig, step: int) -> dict[str, object]:
    return {
        "trainer": "pretrain",
        "step": step,
        "image_vit": model.image.cfg.model_dump(),
        "tactile_vit": model.tactile[0].cfg.model_dump(),
        "tactile_weights": cfg.tactile_weights,
        "clip_weights": str(cfg.clip_weights) if cfg.clip_weights else None,
        "zero_tactile": cfg.zero_tactile,
    }


def save(path: Path, model: VisuoTactileContrast, cfg: PretrainConfig, step: int) -> Path:
    """The whole model, the frozen image encoder included (it may not come from a file)."""
    return save_safetensors(path, model.state_dict(), _meta(model, cfg, step))


def save_tactile_encoder(path: Path, model: VisuoTactileContrast, cfg: PretrainConfig) -> Path:
    tensors = {}
    for i, enc in enumerate(model.tactile):
        tensors.update(prefixed(f"tactile.{i}", enc.state_dict()))
    return save_safetensors(path, tensors, _meta(model, cfg, -1))


def load_tactile_encoders(path: Path) -> list[VisionTransformer]:
    """The pre-trained tactile encoder(s) for policy code: [left, right] (shared: the same
    module twice)."""
    tensors, meta = load_safetensors(path)
    cfg = VitConfig.model_validate(meta["tactile_vit"])
    encoders = []
    for i in range(1 if meta["tactile_weights"] == "shared" else 2):
        enc = VisionTransformer(cfg)
        enc.load_state_dict(unprefixed(f"tactile.{i}", tensors))
        encoders.append(enc)
    return [encoders[0], encoders[-1]]


def load_model(path: Path) -> tuple[VisuoTactileContrast, dict[str, object]]:
    """A saved pre-training model (checkpoint or final), for evaluation."""
    tensors, meta = load_safetensors(path)
    image = VisionTransformer(VitConfig.model_validate(meta["image_vit"]))
    n = 1 if meta["tactile_weights"] == "shared" else 2
    tac_cfg = VitConfig.model_validate(meta["tactile_vit"])
    model = VisuoTactileContrast(image, [VisionTransformer(tac_cfg) for _ in range(n)])
    model.load_state_dict(tensors)
    return model.eval(), meta
