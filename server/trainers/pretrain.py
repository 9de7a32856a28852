"""`pretrain`: masked visuo-tactile contrastive pre-training (ViTaMIn, section III-C).

Step k: V_k = phi_V(current GoPro image with patches masked), T_k = phi_T(both tactile
images at k); one linear layer maps [V_k, T_k] to the CLIP space: F_k. The target is
V_{k+1} = phi_V(the full future image). Loss: the symmetric CLIP loss with a learnable
temperature. phi_V is frozen (CLIP ViT-B/16 from a local file by default); phi_T trains
(CLIP-initialised when weights are given). The future frame of step k is the export's
`future_index[k]`, or k + `future_offset` in the same episode when that is set.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from server.trainers import dataset as ds
from server.trainers.config import Augment, DeviceName, VitConfig, existing_path
from server.trainers.plugin import Trainer, train_extra_run

TACTILE_ENCODER = "tactile_encoder.safetensors"
PRETRAIN_MODEL = "pretrain.safetensors"


class PretrainConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    clip_weights: Path | None = Field(
        None, description="CLIP ViT weights: a local open_clip/OpenAI file or folder"
    )
    vit: VitConfig = Field(default_factory=VitConfig, description="ViT shape without weights")
    tactile_weights: Literal["shared", "separate"] = "shared"
    tactile_from_clip: bool = Field(True, description="initialise phi_T from clip_weights")
    mask_ratio: float = Field(0.5, ge=0.0, lt=1.0, description="share of patches hidden")
    future_offset: int | None = Field(None, ge=1, description="frames ahead; None: export's")
    batch_size: int = Field(64, ge=2)
    epochs: float = Field(10.0, gt=0)
    max_steps: int | None = Field(None, ge=1)
    learning_rate: float = Field(1e-4, gt=0)
    weight_decay: float = Field(0.01, ge=0)
    augment: Augment = Field(default_factory=Augment)
    zero_tactile: bool = Field(False, description="ablation: tactile input all zeros")
    device: DeviceName = "auto"
    mixed_precision: bool = Field(True, description="bf16 autocast on CUDA")
    preload_mb: int = Field(4096, ge=0, description="decode the images into memory if they fit")
    checkpoint_every: int = Field(500, ge=1)
    log_every: int = Field(10, ge=1)
    seed: int = 0

    _weights_exist = field_validator("clip_weights")(existing_path)


def check_dataset(path: Path) -> None:
    with ds.open_pretrain(path):
        pass


TRAINER = Trainer(
    name="pretrain",
    summary="masked visuo-tactile contrastive pre-training of the tactile encoder",
    export_format="pretrain",
    config_model=PretrainConfig,
    run=train_extra_run("server.trainers.contrastive", "pretrain"),
    check_dataset=check_dataset,
)
