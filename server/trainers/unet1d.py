"""The 1-D conditional U-Net of Diffusion Policy (Chi et al., 2023): temporal convolutions
over the action chunk, FiLM-conditioned on the diffusion step and the observation features.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=t.device) * (-math.log(10000) / (half - 1)))
        arg = t.float()[:, None] * freq[None]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


def conv_block(c_in: int, c_out: int, kernel: int, groups: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2),
        nn.GroupNorm(groups, c_out),
        nn.Mish(),
    )


class ConditionalResidualBlock1D(nn.Module):
    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            [conv_block(c_in, c_out, kernel, groups), conv_block(c_out, c_out, kernel, groups)]
        )
        self.cond = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))  # FiLM scale, bias
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.blocks[0](x)
        scale, bias = self.cond(cond)[..., None].chunk(2, dim=1)
        out = self.blocks[1](scale * out + bias)
        return out + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """(B, T, action_dim) noisy actions, (B,) steps, (B, cond_dim) -> (B, T, action_dim)."""

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        down_dims: tuple[int, ...] = (256, 512, 1024),
        step_embed_dim: int = 128,
        kernel: int = 5,
        groups: int = 8,
    ) -> None:
        super().__init__()
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        c = step_embed_dim + cond_dim
        dims = [action_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:], strict=True))
        self.down = nn.ModuleList()
        for i, (d_in, d_out) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        ConditionalResidualBlock1D(d_in, d_out, c, kernel, groups),
                        ConditionalResidualBlock1D(d_out, d_out, c, kernel, groups),
                        nn.Conv1d(d_out, d_out, 3, 2, 1) if not last else nn.Identity(),
                    ]
                )
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList(
            [ConditionalResidualBlock1D(mid, mid, c, kernel, groups) for _ in range(2)]
        )
        self.up = nn.ModuleList()
        for d_out, d_in in reversed(pairs[1:]):  # one upsampling per downsampling
            self.up.append(
                nn.ModuleList(
                    [
                        ConditionalResidualBlock1D(2 * d_in, d_out, c, kernel, groups),
                        ConditionalResidualBlock1D(d_out, d_out, c, kernel, groups),
                        nn.ConvTranspose1d(d_out, d_out, 4, 2, 1),
                    ]
                )
            )
        self.final = nn.Sequential(
            conv_block(down_dims[0], down_dims[0], kernel, groups),
            nn.Conv1d(down_dims[0], action_dim, 1),
        )

    def forward(self, x: torch.Tensor, step: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        x = x.transpose(1, 2)
        if step.ndim == 0:
            step = step.expand(x.shape[0])
        c = torch.cat([self.step_encoder(step.to(x.device)), cond], dim=-1)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, c), c)
            skips.append(x)
            x = downsample(x)
        for res in self.mid:
            x = res(x, c)
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res2(res1(x, c), c))
        return self.final(x).transpose(1, 2)
