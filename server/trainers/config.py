"""The trainers' config pieces that need no torch (so that listing trainers stays cheap)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field

DeviceName = Literal["auto", "cpu", "cuda"]


class VitConfig(BaseModel):
    """A ViT's shape. ViT-B/16 is the default; tests use tiny ones."""

    image_size: int = Field(224, ge=8)
    patch_size: int = Field(16, ge=2)
    width: int = Field(768, ge=8)
    layers: int = Field(12, ge=1)
    heads: int = Field(12, ge=1)
    output_dim: int = Field(512, ge=8)
    quick_gelu: bool = True  # OpenAI's weights; open_clip's LAION ones use GELU


class Augment(BaseModel):
    """Per-sample photometric and geometric jitter of the inputs (not of the targets)."""

    brightness: float = Field(0.1, ge=0, le=1)
    contrast: float = Field(0.1, ge=0, le=1)
    shift: float = Field(0.0, ge=0, le=0.5, description="random translation, share of size")


def existing_path(value: Path | None) -> Path | None:
    """A config's weights path must exist when given (nothing is downloaded)."""
    if value is not None and not Path(value).expanduser().exists():
        raise ValueError(f"file not found: {Path(value).expanduser()}")
    return Path(value).expanduser() if value is not None else None
