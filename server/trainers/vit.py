"""A CLIP vision tower (ViT) whose parameter names are those of OpenAI CLIP and open_clip,
so their ViT-B/16 weights load from a local file; and patch masking as in MAE.

open_clip itself is not used: it imports torchvision, whose PyPI build does not load with
the CPU torch wheel (docs/training.md). The architecture is small enough to own.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import nn

from server.trainers.config import VitConfig
from server.trainers.plugin import TrainerError

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
WEIGHT_FILES = ("open_clip_model.safetensors", "open_clip_pytorch_model.bin", "model.safetensors")


class QuickGELU(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.sigmoid(1.702 * x)


class ResidualAttentionBlock(nn.Module):
    def __init__(self, width: int, heads: int, act: type[nn.Module]) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(width)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.ln_2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential()
        self.mlp.add_module("c_fc", nn.Linear(width, 4 * width))
        self.mlp.add_module("gelu", act())
        self.mlp.add_module("c_proj", nn.Linear(4 * width, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.ln_1(x)
        x = x + self.attn(y, y, y, need_weights=False)[0]
        return x + self.mlp(self.ln_2(x))


class Transformer(nn.Module):
    def __init__(self, width: int, layers: int, heads: int, act: type[nn.Module]) -> None:
        super().__init__()
        self.resblocks = nn.ModuleList(
            ResidualAttentionBlock(width, heads, act) for _ in range(layers)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for block in self.resblocks:
            x = block(x)
        return x


class VisionTransformer(nn.Module):
    """CLIP's image encoder: (B, 3, H, W) in [0, 1] -> (B, output_dim) embeddings."""

    def __init__(self, cfg: VitConfig) -> None:
        super().__init__()
        if cfg.image_size % cfg.patch_size or cfg.width % cfg.heads:
            raise TrainerError("ViT: image_size % patch_size and width % heads must be 0")
        self.cfg = cfg
        grid = cfg.image_size // cfg.patch_size
        scale = cfg.width**-0.5
        self.conv1 = nn.Conv2d(3, cfg.width, cfg.patch_size, cfg.patch_size, bias=False)
        self.class_embedding = nn.Parameter(scale * torch.randn(cfg.width))
        self.positional_embedding = nn.Parameter(scale * torch.randn(grid * grid + 1, cfg.width))
        self.ln_pre = nn.LayerNorm(cfg.width)
        act = QuickGELU if cfg.quick_gelu else nn.GELU
        self.transformer = Transformer(cfg.width, cfg.layers, cfg.heads, act)
        self.ln_post = nn.LayerNorm(cfg.width)
        self.proj = nn.Parameter(scale * torch.randn(cfg.width, cfg.output_dim))
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(CLIP_STD).view(1, 3, 1, 1), persistent=False)

    @property
    def n_patches(self) -> int:
        return self.positional_embedding.shape[0] - 1

    def forward(self, images: torch.Tensor, keep: torch.Tensor | None = None) -> torch.Tensor:
        """`keep` (B, K) patch indices: only those patches are seen (MAE-style masking)."""
        x = (images - self.mean) / self.std
        x = self.conv1(x).flatten(2).transpose(1, 2)  # (B, P, W)
        x = x + self.positional_embedding[1:]
        if keep is not None:
            x = torch.gather(x, 1, keep[..., None].expand(-1, -1, x.shape[-1]))
        cls = (self.class_embedding + self.positional_embedding[0]).expand(x.shape[0], 1, -1)
        x = self.ln_pre(torch.cat([cls.to(x.dtype), x], dim=1))
        x = self.transformer(x)
        return self.ln_post(x[:, 0]) @ self.proj


def random_keep(batch: int, n_patches: int, mask_ratio: float, device=None) -> torch.Tensor:
    """Indices of the patches left visible, a random (1 - mask_ratio) share per image."""
    n_keep = max(1, round(n_patches * (1.0 - mask_ratio)))
    noise = torch.rand(batch, n_patches, device=device)
    return noise.argsort(dim=1)[:, :n_keep]


def config_from_state_dict(state: dict[str, torch.Tensor], quick_gelu: bool = True) -> VitConfig:
    """The ViT shape that a CLIP visual state dict (keys without `visual.`) describes."""
    width, _, patch, _ = state["conv1.weight"].shape
    grid = int(math.isqrt(state["positional_embedding"].shape[0] - 1))
    layers = len({k.split(".")[2] for k in state if k.startswith("transformer.resblocks.")})
    return VitConfig(
        image_size=grid * patch,
        patch_size=patch,
        width=width,
        layers=layers,
        heads=max(1, width // 64),
        output_dim=state["proj"].shape[1],
        quick_gelu=quick_gelu,
    )


def read_clip_visual_state(path: Path) -> dict[str, torch.Tensor]:
    """The `visual.*` tensors of a CLIP checkpoint at a local path: an open_clip
    safetensors/bin file, OpenAI's TorchScript `.pt`, or a folder holding one of them."""
    path = Path(path).expanduser()
    if path.is_dir():
        candidates = [path / name for name in WEIGHT_FILES if (path / name).is_file()]
        if not candidates:
            raise TrainerError(f"no CLIP weights in {path} (looked for {', '.join(WEIGHT_FILES)})")
        path = candidates[0]
    if not path.is_file():
        raise TrainerError(f"CLIP weights file not found: {path}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = load_file(str(path))
    else:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except (RuntimeError, ValueError, OSError):
            state = torch.jit.load(str(path), map_location="cpu").state_dict()
        state = state.get("state_dict", state)
    visual = {}
    for key, value in state.items():
        key = key.removeprefix("module.")
        if key.startswith("visual."):
            visual[key.removeprefix("visual.")] = value
    if "conv1.weight" not in visual:
        raise TrainerError(f"{path} holds no CLIP vision tower (no visual.conv1.weight)")
    return visual


def load_clip_vit(path: Path, quick_gelu: bool = True) -> VisionTransformer:
    """A VisionTransformer with the CLIP weights of a local file or folder."""
    state = read_clip_visual_state(path)
    model = VisionTransformer(config_from_state_dict(state, quick_gelu))
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing:
        raise TrainerError(f"{path}: CLIP weights lack {', '.join(missing[:5])}")
    return model


def build_vit(cfg: VitConfig, weights: Path | None, quick_gelu: bool = True) -> VisionTransformer:
    """From CLIP weights when a path is given (its shape wins), else randomly initialised."""
    return load_clip_vit(weights, quick_gelu) if weights is not None else VisionTransformer(cfg)
