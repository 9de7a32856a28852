"""The plugin interface: discovery through entry points, config validation, the CLI's
refusals before training, the command trainer."""

from __future__ import annotations

import importlib
import json
import sys
import textwrap
from pathlib import Path

import pytest
from typer.testing import CliRunner

from server.cli import app
from server.trainers import runs
from server.trainers.plugin import ENTRY_POINT_GROUP, Trainer, TrainerError, discover, get_trainer

runner = CliRunner()


def _train(tmp_path: Path, *args: str):
    result = runner.invoke(app, ["train", *args, "--data", str(tmp_path / "root")])
    result.text = " ".join(result.output.split())  # rich wraps long lines
    return result


def test_builtins_are_found_through_the_entry_point_group():
    from importlib.metadata import entry_points

    names = {ep.name for ep in entry_points(group=ENTRY_POINT_GROUP)}
    assert {"command", "pretrain", "policy"} <= names
    found, broken = discover()
    assert not broken
    assert found["pretrain"].export_format == "pretrain"
    assert found["policy"].export_format == "umi"
    assert all(isinstance(t, Trainer) for t in found.values())


def test_a_third_party_trainer_plugs_in(tmp_path, monkeypatch):
    (tmp_path / "my_trainer.py").write_text(
        textwrap.dedent(
            """
            from pydantic import BaseModel
            from server.trainers.plugin import Trainer

            class Cfg(BaseModel):
                steps: int = 3

            def run(dataset, cfg, out, reporter):
                for step in range(1, cfg.steps + 1):
                    reporter.metrics(step, loss=1.0 / step)
                return f"ran {cfg.steps} steps on {dataset.name}"

            TRAINER = Trainer("mine", "a test plugin", "any", Cfg, run)
            """
        )
    )
    dist = tmp_path / "my_trainer-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-trainer\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\nmine = my_trainer:TRAINER\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    assert get_trainer("mine").summary == "a test plugin"
    dataset = tmp_path / "some-export"
    dataset.mkdir()
    result = _train(tmp_path, "mine", "--dataset", str(dataset), "--set", "steps=4")
    assert result.exit_code == 0, result.output
    assert "ran 4 steps on some-export" in result.text
    (folder,) = (tmp_path / "root" / "runs").iterdir()
    assert [r["step"] for r in runs.read_metrics(folder)] == [1, 2, 3, 4]
    assert json.loads((folder / runs.CONFIG_JSON).read_text()) == {"steps": 4}
    assert runs.load_info(folder).state == "done"
    sys.modules.pop("my_trainer", None)


def test_a_config_that_does_not_validate_names_the_field(tmp_path, pretrain_export):
    path, _ = pretrain_export
    result = _train(tmp_path, "pretrain", "--dataset", str(path), "--set", "mask_ratio=1.5")
    assert result.exit_code == 1
    assert "mask_ratio" in result.text and "less than 1" in result.text
    config = tmp_path / "cfg.json"
    config.write_text(json.dumps({"batch_size": "many", "no_such_field": 1}))
    result = _train(tmp_path, "pretrain", "--dataset", str(path), "--config", str(config))
    assert result.exit_code == 1
    assert "batch_size" in result.text and "no_such_field" in result.text
    assert not (tmp_path / "root" / "runs").exists() or not any(
        (tmp_path / "root" / "runs").iterdir()
    )


def test_nested_overrides_and_the_config_listing(tmp_path):
    assert runs.parse_overrides(["vit.width=64", "augment.shift=0.1", "device=cpu"]) == {
        "vit": {"width": 64},
        "augment": {"shift": 0.1},
        "device": "cpu",
    }
    with pytest.raises(TrainerError, match="key=value"):
        runs.parse_overrides(["novalue"])
    result = _train(tmp_path, "policy", "--show-config")
    assert result.exit_code == 0
    assert "obs_horizon = 2" in result.text and "action_horizon = 16" in result.text


def test_a_dataset_of_the_wrong_format_is_refused_before_training(
    tmp_path, pretrain_export, umi_export
):
    path, _ = pretrain_export
    result = _train(tmp_path, "policy", "--dataset", str(path))
    assert result.exit_code == 1
    assert "lacks robot0_eef_pos" in result.text
    not_zarr = tmp_path / "notes"
    not_zarr.mkdir()
    (not_zarr / "readme.txt").write_text("not a dataset")
    result = _train(tmp_path, "pretrain", "--dataset", str(not_zarr))
    assert result.exit_code == 1 and "is not a pretrain export" in result.text
    result = _train(tmp_path, "pretrain", "--dataset", str(umi_export))
    assert result.exit_code == 1 and "lacks future_index" in result.text
    result = _train(tmp_path, "pretrain", "--dataset", "no-such-export")
    assert result.exit_code == 1 and "no dataset 'no-such-export'" in result.text
    runs_root = tmp_path / "root" / "runs"
    assert not runs_root.exists() or not any(runs_root.iterdir())  # nothing started


def test_a_missing_weights_file_names_the_path(tmp_path, pretrain_export):
    path, _ = pretrain_export
    missing = tmp_path / "weights" / "ViT-B-16.safetensors"
    result = _train(
        tmp_path, "pretrain", "--dataset", str(path), "--set", f"clip_weights={missing}"
    )
    assert result.exit_code == 1
    assert "clip_weights" in result.text and str(missing) in "".join(result.output.split())
    from server.trainers.vit import load_clip_vit

    folder = tmp_path / "weights"
    folder.mkdir()
    with pytest.raises(TrainerError, match="no CLIP weights in .*weights"):
        load_clip_vit(folder)


def test_the_command_trainer_streams_output_and_keeps_the_exit_status(tmp_path, umi_export):
    script = "import sys; print('training on', sys.argv[1]); print('epoch 1'); sys.exit(3)"
    command = f'{sys.executable} -c "{script}" {{dataset}}'
    result = _train(
        tmp_path, "command", "--dataset", str(umi_export), "--set", f"command={command}"
    )
    assert result.exit_code == 1
    assert "exited with status 3" in result.text
    (folder,) = (tmp_path / "root" / "runs").iterdir()
    log = (folder / runs.LOG).read_text()
    assert f"training on {umi_export}" in log and "epoch 1" in log
    assert runs.load_info(folder).state == "failed"
    ok = f"{sys.executable} -c \"print('fine')\""
    result = _train(tmp_path, "command", "--dataset", str(umi_export), "--set", f"command={ok}")
    assert result.exit_code == 0 and "status 0" in result.text


def _open_clip_visual_keys(layers: int) -> list[str]:
    """The vision tower's parameter names in open_clip / OpenAI CLIP checkpoints."""
    keys = ["class_embedding", "positional_embedding", "proj", "conv1.weight"]
    keys += [f"{n}.{p}" for n in ("ln_pre", "ln_post") for p in ("weight", "bias")]
    for i in range(layers):
        block = f"transformer.resblocks.{i}"
        keys += [f"{block}.attn.in_proj_weight", f"{block}.attn.in_proj_bias"]
        for name in ("ln_1", "ln_2", "attn.out_proj", "mlp.c_fc", "mlp.c_proj"):
            keys += [f"{block}.{name}.weight", f"{block}.{name}.bias"]
    return keys


def test_clip_weights_in_open_clip_layout_load_from_a_local_file(tmp_path):
    import torch
    from safetensors.torch import save_file

    from server.trainers.config import VitConfig
    from server.trainers.vit import VisionTransformer, load_clip_vit

    source = VisionTransformer(VitConfig(image_size=32, patch_size=8, width=64, layers=2,
                                         heads=1, output_dim=24))  # fmt: skip
    state = source.state_dict()
    assert sorted(state) == sorted(_open_clip_visual_keys(2))
    checkpoint = {f"visual.{k}": v for k, v in state.items()}
    checkpoint["logit_scale"] = torch.tensor(4.6)  # the text tower's keys are ignored
    checkpoint["transformer.resblocks.0.ln_1.weight"] = torch.ones(8)
    folder = tmp_path / "ViT-tiny"
    folder.mkdir()
    save_file(checkpoint, str(folder / "open_clip_model.safetensors"))
    loaded = load_clip_vit(folder)
    assert (loaded.cfg.image_size, loaded.cfg.patch_size, loaded.cfg.width) == (32, 8, 64)
    assert (loaded.cfg.layers, loaded.cfg.output_dim) == (2, 24)
    x = torch.rand(2, 3, 32, 32)
    assert torch.allclose(loaded(x), source(x), atol=1e-6)
