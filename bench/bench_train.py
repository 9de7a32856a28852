"""Training benchmark (issue 9): pre-training and policy training samples per second at the
paper's sizes (CLIP ViT-B/16 encoders at 224x224, random weights; the policy's U-Net at
Diffusion Policy's (256, 512, 1024)), and the policy's inference latency (one action chunk,
16 DDIM steps). The limit, measured in the same run, is the encoders' own arithmetic on
tensors already in memory (the ViT passes one training sample needs, nothing else).

    python -m bench.bench_train [--device cpu|cuda] [--batch N] [--steps N]

On a GPU machine: `python -m bench.bench_train --device cuda --batch 64` (bf16 autocast for
pre-training as the trainer does).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import torch

from server.trainers import diffusion as df
from server.trainers import policy as po
from server.trainers import pretrain as pt
from server.trainers.runs import RunReporter
from server.trainers.vit import VisionTransformer, VitConfig, random_keep
from synth.datasets import pretrain_set, umi_set


class Clock(RunReporter):
    """Keeps the time of every step."""

    def __init__(self, folder: Path) -> None:
        super().__init__(folder)
        self.times: list[float] = []

    def metrics(self, step: int, **values: float) -> None:
        if "loss" in values:
            self.times.append(time.perf_counter())
        super().metrics(step, **values)


def steady_rate(times: list[float], batch: int) -> float:
    """Samples/s over the steps after the first (warm-up)."""
    if len(times) < 2:
        return float("nan")
    return batch * (len(times) - 1) / (times[-1] - times[0])


def train_rate(trainer, dataset: Path, out: Path, batch: int, steps: int, **values) -> float:
    (out / "checkpoints").mkdir(parents=True)
    cfg = trainer.validate_config(
        {
            **values,
            "batch_size": batch,
            "max_steps": steps,
            "log_every": 1,
            "checkpoint_every": 10**9,
        }
    )
    clock = Clock(out)
    trainer.run(dataset, cfg, out, clock)
    clock.close()
    return steady_rate(clock.times, batch)


def encoder_limit(
    device: torch.device, batch: int, passes: list[tuple[bool, float]], amp: bool
) -> float:
    """Samples/s of the bare ViT-B/16 passes a sample needs, on tensors in memory: each
    pass is (with backward, share of patches masked)."""
    vit = VisionTransformer(VitConfig()).to(device)
    x = torch.rand(batch, 3, 224, 224, device=device)

    def once() -> None:
        with torch.autocast(device.type, enabled=amp, dtype=torch.bfloat16):
            for backward, mask in passes:
                keep = random_keep(batch, vit.n_patches, mask, device) if mask else None
                if backward:
                    vit(x, keep).float().sum().backward()
                else:
                    with torch.no_grad():
                        vit(x, keep)
        if device.type == "cuda":
            torch.cuda.synchronize()

    once()
    t0 = time.perf_counter()
    once()
    return batch / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--batch", type=int, default=None, help="default: 4 on CPU, 64 on CUDA")
    ap.add_argument("--steps", type=int, default=3, help="optimiser steps (first is warm-up)")
    ap.add_argument("--only", choices=["pretrain", "policy", "latency"], default=None)
    args = ap.parse_args(argv if argv is not None else [])
    device = torch.device(args.device)
    batch = args.batch or (64 if device.type == "cuda" else 4)
    name = torch.cuda.get_device_name(0) if device.type == "cuda" else "CPU"
    print(f"device: {name} ({device}); torch {torch.__version__}, {torch.get_num_threads()} "
          f"threads; batch {batch}, {args.steps} steps; load average "
          f"{os.getloadavg()[0]:.1f}")  # fmt: skip
    amp = device.type == "cuda"
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        pre, _ = pretrain_set(root / "pre.zarr.zip", episodes=2, frames=max(8, batch), size=224)
        umi = umi_set(root / "umi.zarr.zip", episodes=2, hold=4, move=max(8, batch), size=224)
        if args.only in (None, "pretrain"):
            bench_pretrain(pre, root, device, batch, args.steps, amp)
        if args.only in (None, "policy"):
            bench_policy(umi, root, device, batch, args.steps)
        if args.only == "latency":  # an untrained policy of the paper's size: same arithmetic
            checkpoint = root / "untrained.safetensors"
            cfg = po.PolicyConfig(device=device.type, frame_hz=10.0)
            df.save(checkpoint, df.DiffusionPolicy(cfg, df.build_encoder(cfg)), 0)
            print_latency(df.Predictor(checkpoint, device=device.type), umi)


def bench_pretrain(pre: Path, root: Path, device, batch: int, steps: int, amp: bool) -> None:
    rate = train_rate(pt.TRAINER, pre, root / "pt", batch, steps, device=device.type)
    # phi_T on both fingers (forward + backward), phi_V on the masked image and on the
    # future image (its embedding is cached once per frame: the first epoch pays it)
    passes = [(True, 0.0), (True, 0.0), (False, 0.5), (False, 0.0)]
    limit = encoder_limit(device, batch, passes, amp)
    print(f"pretrain (ViT-B/16 frozen phi_V + trained phi_T, 224x224, mask 0.5): "
          f"{rate:.2f} samples/s; limit (phi_T x2 forward+backward, phi_V masked + full "
          f"forward, alone): {limit:.2f} samples/s; ratio {rate / limit:.2f}")  # fmt: skip


def bench_policy(umi: Path, root: Path, device, batch: int, steps: int) -> None:
    cfg = {"device": device.type, "frame_hz": 10.0}
    rate = train_rate(po.TRAINER, umi, root / "po", batch, steps, **cfg)
    # 2 observation steps x (GoPro + 2 tactile) = 6 encoder passes with backward
    limit = encoder_limit(device, batch, [(True, 0.0)] * 6, amp=False)
    print(f"policy (ViT-B/16 image + tactile encoders fine-tuned, obs 2, U-Net 256-512-1024):"
          f" {rate:.2f} samples/s; limit (the 6 ViT-B/16 forward+backward passes alone): "
          f"{limit:.2f} samples/s; ratio {rate / limit:.2f}")  # fmt: skip
    print_latency(df.Predictor(root / "po" / po.POLICY_FILE, device=device.type), umi)


def print_latency(predictor: df.Predictor, umi: Path) -> None:
    median, worst, calls = inference_latency(predictor, umi)
    print(f"policy inference (one chunk of 16 actions, 16 DDIM steps): median "
          f"{median:.0f} ms, worst {worst:.0f} ms over {calls} calls")  # fmt: skip


def inference_latency(predictor: df.Predictor, umi: Path, calls: int = 5):
    import numpy as np

    from server.trainers import dataset as ds

    with ds.open_umi(umi) as buffer:
        frames = np.array([2, 3])
        images = [buffer.images(k, frames) for k in ds.IMAGE_KEYS]
        pos, rot = buffer.array(ds.EEF_POS)[frames], buffer.array(ds.EEF_ROT)[frames]
        width = buffer.array(ds.GRIPPER_WIDTH)[frames]
    times = []
    for _ in range(calls + 1):
        t0 = time.perf_counter()
        predictor.act(*images, pos, rot, width, np.array([0.0, 0.1]))
        times.append((time.perf_counter() - t0) * 1e3)
    times = sorted(times[1:])  # the first call warms up
    return times[len(times) // 2], times[-1], calls


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
