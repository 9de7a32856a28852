"""`policy`: the visuo-tactile diffusion policy (ViTaMIn, section III-D), trained on the UMI
export.

Observations (horizon 2 by default, one policy step apart): the GoPro image through the
CLIP image encoder, both tactile images through the tactile encoder (optionally the one
`pretrain` saved, frozen or fine-tuned), and the low-dimensional state as UMI represents
it: the TCP poses relative to the current one (position + 6-D rotation) and the gripper
width. Actions: 16 steps at 10 Hz of TCP pose relative to the current pose plus gripper
width (UMI's relative action representation). A 1-D conditional U-Net predicts the noise;
training adds DDPM noise, inference samples with DDIM (both schedulers from `diffusers`).
The checkpoint (safetensors) holds the weights, the normaliser statistics and the config.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from server.trainers import dataset as ds
from server.trainers.config import Augment, DeviceName, VitConfig, existing_path
from server.trainers.plugin import Trainer, train_extra_run

POLICY_FILE = "policy.safetensors"
LOWDIM = 10  # relative pose (3 + 6) + gripper width, per observation step
ACTION_DIM = 10  # the same, per action step


class PolicyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    clip_weights: Path | None = Field(
        None, description="CLIP ViT weights (local open_clip/OpenAI file or folder)"
    )
    vit: VitConfig = Field(default_factory=VitConfig, description="ViT shape without weights")
    image_trainable: bool = Field(True, description="fine-tune the image encoder")
    tactile_encoder: Path | None = Field(
        None, description="pretrain's tactile_encoder.safetensors (else a fresh encoder)"
    )
    tactile_trainable: bool = True
    zero_tactile: bool = Field(False, description="ablation: tactile input all zeros")
    obs_horizon: int = Field(2, ge=1)
    action_horizon: int = Field(16, ge=2)
    policy_hz: float = Field(10.0, gt=0)
    frame_hz: float = Field(59.94, gt=0, description="the export's frame rate (GoPro)")
    down_dims: tuple[int, ...] = (256, 512, 1024)
    step_embed_dim: int = Field(128, ge=8)
    train_timesteps: int = Field(100, ge=2)
    prediction_type: Literal["epsilon", "sample"] = Field(
        "epsilon", description="what the U-Net predicts: the noise (Diffusion Policy) or x0"
    )
    inference_steps: int = Field(16, ge=1)
    batch_size: int = Field(64, ge=1)
    epochs: float = Field(60.0, gt=0)
    max_steps: int | None = Field(None, ge=1)
    learning_rate: float = Field(1e-4, gt=0)
    encoder_learning_rate: float = Field(3e-5, gt=0)
    weight_decay: float = Field(1e-6, ge=0)
    augment: Augment = Field(default_factory=Augment)
    preload_mb: int = Field(4096, ge=0)
    device: DeviceName = "auto"
    checkpoint_every: int = Field(1000, ge=1)
    log_every: int = Field(20, ge=1)
    seed: int = 0

    _weights_exist = field_validator("clip_weights", "tactile_encoder")(existing_path)

    @property
    def stride(self) -> int:
        """Frames between two policy steps."""
        return max(1, round(self.frame_hz / self.policy_hz))


def check_dataset(path: Path) -> None:
    with ds.open_umi(path):
        pass


TRAINER = Trainer(
    name="policy",
    summary="visuo-tactile diffusion policy (1-D U-Net, DDPM training, DDIM sampling)",
    export_format="umi",
    config_model=PolicyConfig,
    run=train_extra_run("server.trainers.diffusion", "policy"),
    check_dataset=check_dataset,
)
