"""`vitamin-server policy serve CHECKPOINT`: a small HTTP endpoint for a robot-side loop.

POST /act with the latest `obs_horizon` observations (oldest first; images as base64 JPEG)
returns the action chunk (absolute TCP poses, gripper widths) with the time each is for.
GET /info describes the policy.
"""

from __future__ import annotations

import base64
from pathlib import Path

import numpy as np
from fastapi import FastAPI, HTTPException
from pydantic import BaseModel, Field

from server.trainers.diffusion import ActionChunk, Predictor


class Observation(BaseModel):
    timestamp: float = Field(..., description="seconds, on the robot's clock")
    eef_pos: list[float] = Field(..., min_length=3, max_length=3)
    eef_rot_axis_angle: list[float] = Field(..., min_length=3, max_length=3)
    gripper_width: float
    camera0_rgb: str = Field(..., description="base64 JPEG")
    camera0_left_tactile: str
    camera0_right_tactile: str


class ActRequest(BaseModel):
    observations: list[Observation] = Field(..., min_length=1)


class PolicyInfo(BaseModel):
    checkpoint: str
    obs_horizon: int
    action_horizon: int
    policy_hz: float
    image_size: int


def decode_jpeg(data: str, what: str) -> np.ndarray:
    import simplejpeg

    try:
        return simplejpeg.decode_jpeg(base64.b64decode(data, validate=True), colorspace="RGB")
    except (ValueError, RuntimeError) as exc:
        raise HTTPException(422, f"{what}: not a base64 JPEG ({exc})") from exc


def create_policy_app(checkpoint: Path, device: str = "cpu") -> FastAPI:
    predictor = Predictor(checkpoint, device)
    cfg = predictor.policy.cfg
    app = FastAPI(title="ViTaMIn policy", version="1.0")

    @app.get("/info", response_model=PolicyInfo)
    def info() -> PolicyInfo:
        return PolicyInfo(
            checkpoint=str(checkpoint),
            obs_horizon=cfg.obs_horizon,
            action_horizon=cfg.action_horizon,
            policy_hz=cfg.policy_hz,
            image_size=predictor.policy.encoder.size,
        )

    @app.post("/act", response_model=ActionChunk)
    def act(req: ActRequest) -> ActionChunk:
        obs = req.observations[-cfg.obs_horizon :]
        obs = [obs[0]] * (cfg.obs_horizon - len(obs)) + obs  # too few: repeat the oldest
        images = {
            key: np.stack([decode_jpeg(getattr(o, key), key) for o in obs])
            for key in ("camera0_rgb", "camera0_left_tactile", "camera0_right_tactile")
        }
        return predictor.act(
            images["camera0_rgb"],
            images["camera0_left_tactile"],
            images["camera0_right_tactile"],
            np.array([o.eef_pos for o in obs]),
            np.array([o.eef_rot_axis_angle for o in obs]),
            np.array([[o.gripper_width] for o in obs]),
            np.array([o.timestamp for o in obs]),
        )

    return app
