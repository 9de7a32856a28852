"""The demo's training part: a short `pretrain` and a short `policy` run (tiny encoders)
on the demo's own exports, through the same run folders the CLI and the jobs use."""

from __future__ import annotations

from pathlib import Path

from server.storage import DataRoot
from server.trainers import runs
from server.trainers.plugin import get_trainer
from synth.datasets import TINY_POLICY, TINY_VIT


def short_run(root: DataRoot, trainer: str, dataset: Path, config: dict) -> runs.RunInfo:
    info = runs.create_run(root.runs, get_trainer(trainer), dataset, config)
    return runs.execute(runs.run_dir(root.runs, info.id))


def describe(root: DataRoot, info: runs.RunInfo) -> str:
    folder = runs.run_dir(root.runs, info.id)
    losses = [row["loss"] for row in runs.read_metrics(folder) if "loss" in row]
    curve = f"loss {losses[0]:.4f} -> {losses[-1]:.4f}" if losses else "no loss reported"
    artifacts = ", ".join(sorted(p.name for p in folder.glob("*.safetensors")))
    return f"{info.trainer}: {info.state}, {curve}; {folder} ({artifacts})\n  {info.message}"


def train_on_exports(
    data_root: Path, pretrain_export: Path, umi_export: Path, frame_hz: float = 59.94
) -> list[str]:
    """Pre-train the tactile encoder, then train a policy that starts from it."""
    root = DataRoot(data_root).init()
    pre = short_run(
        root, "pretrain", pretrain_export,
        {"vit": TINY_VIT, "batch_size": 32, "max_steps": 150, "learning_rate": 1e-3,
         "log_every": 10, "device": "cpu"},
    )  # fmt: skip
    lines = [describe(root, pre)]
    if pre.state != "done":
        return lines
    encoder = runs.run_dir(root.runs, pre.id) / "tactile_encoder.safetensors"
    policy = short_run(
        root, "policy", umi_export,
        {**TINY_POLICY, "vit": TINY_VIT, "max_steps": 150, "frame_hz": frame_hz,
         "tactile_encoder": str(encoder), "device": "cpu"},
    )  # fmt: skip
    lines.append(describe(root, policy))
    return lines
