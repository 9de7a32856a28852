"""What the torch trainers share: device choice, image tensors, augmentation, and
checkpoints written beside then renamed (safetensors)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from server.trainers.config import Augment, DeviceName
from server.trainers.plugin import LossNotFinite, TrainerError


def pick_device(name: DeviceName) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise TrainerError("device cuda asked for, but torch sees no CUDA device")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def to_tensor(images: np.ndarray, size: int, device: torch.device) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, size, size) float in [0, 1] on `device`."""
    x = torch.from_numpy(np.ascontiguousarray(images)).to(device)
    x = x.permute(0, 3, 1, 2).float().div_(255.0)
    if x.shape[-1] != size or x.shape[-2] != size:
        x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
    return x


def augment(x: torch.Tensor, cfg: Augment, gen: torch.Generator | None = None) -> torch.Tensor:
    b = x.shape[0]

    def jitter(amount: float) -> torch.Tensor:
        r = torch.rand(b, 1, 1, 1, generator=gen, device="cpu").to(x.device)
        return 1.0 + (r * 2 - 1) * amount

    if cfg.brightness:
        x = x * jitter(cfg.brightness)
    if cfg.contrast:
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        x = (x - mean) * jitter(cfg.contrast) + mean
    if cfg.shift:
        limit = max(1, int(cfg.shift * x.shape[-1]))
        dy, dx = (int(v) for v in torch.randint(-limit, limit + 1, (2,), generator=gen))
        x = torch.roll(x, shifts=(dy, dx), dims=(2, 3))
    return x.clamp(0, 1)


def check_finite(loss: torch.Tensor, step: int) -> float:
    value = float(loss.detach())
    if not np.isfinite(value):
        raise LossNotFinite(step, value)
    return value


def save_safetensors(
    path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, object]
) -> Path:
    """Write a safetensors file beside `path`, then rename it into place."""
    from safetensors.torch import save_file

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    flat = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    save_file(flat, str(tmp), metadata={k: json.dumps(v) for k, v in metadata.items()})
    os.replace(tmp, path)
    return path


def load_safetensors(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, object]]:
    from safetensors import safe_open
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise TrainerError(f"checkpoint not found: {path}")
    with safe_open(str(path), framework="pt") as f:
        meta = {k: json.loads(v) for k, v in (f.metadata() or {}).items()}
    return load_file(str(path)), meta


def prefixed(prefix: str, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {f"{prefix}.{k}": v for k, v in state.items()}


def unprefixed(prefix: str, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    p = f"{prefix}."
    return {k.removeprefix(p): v for k, v in state.items() if k.startswith(p)}
