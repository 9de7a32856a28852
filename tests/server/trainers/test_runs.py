"""Runs as jobs on the real server: the API starts one, the run page shows its curves, a
cancel keeps the last checkpoint; a NaN loss stops a run with the step."""

from __future__ import annotations

import shutil
from pathlib import Path

from typer.testing import CliRunner

from server.cli import app
from server.trainers.torchutil import load_safetensors
from synth.datasets import TINY_POLICY, umi_set
from synth.live import live_server


def test_a_cancelled_run_keeps_its_last_checkpoint(tmp_path, umi_export):
    srv = live_server(tmp_path)
    try:
        export = srv.data_root / "exports" / "umi-demo"
        export.mkdir(parents=True)
        shutil.copy(umi_export, export / "dataset.zarr.zip")
        config = {**TINY_POLICY, "max_steps": 100000, "checkpoint_every": 5, "log_every": 5,
                  "device": "cpu"}  # fmt: skip
        with srv.client(srv.user_token) as c:
            r = c.post("/api/v1/runs", json={"trainer": "policy", "dataset": "umi-demo",
                                             "config": config})  # fmt: skip
            assert r.status_code == 202, r.text
            run = r.json()
            assert run["state"] == "queued" and run["job_id"]
            bad = c.post("/api/v1/runs", json={"trainer": "policy", "dataset": "umi-demo",
                                               "config": {"obs_horizon": 0}})  # fmt: skip
            assert bad.status_code == 422 and "obs_horizon" in bad.json()["detail"]
            metrics_url = f"/api/v1/runs/{run['id']}/metrics"
            srv.wait_for(lambda: len(c.get(metrics_url).json()) >= 2, 240, "2 metric rows")
            assert c.post(f"/api/v1/runs/{run['id']}/cancel").status_code == 202

            def ended():
                view = c.get(f"/api/v1/runs/{run['id']}").json()
                return view if view["state"] not in ("queued", "running") else None

            view = srv.wait_for(ended, 120, "the run to stop")
            assert view["state"] == "cancelled", view
            assert "checkpoints/last.safetensors" in view["artifacts"]
            _, meta = load_safetensors(Path(srv.data_root / "runs" / run["id"] / "checkpoints"
                                            / "last.safetensors"))  # fmt: skip
            assert meta["step"] >= 10
            job = c.get(f"/api/v1/jobs/{run['job_id']}").json()
            assert job["state"] == "cancelled" and "cancelled" in job["message"], job
            c.cookies.set("vitamin_token", srv.user_token)
            page = c.get(f"/runs/{run['id']}")
            assert page.status_code == 200
            assert 'id="plot-loss"' in page.text and "<svg" in page.text
            listing = c.get("/runs")
            assert run["id"] in listing.text and "umi-demo" in listing.text
            assert "obs_horizon" in listing.text  # the form shows each config's defaults
            bad_form = c.post("/runs", data={"trainer": "policy", "dataset": "umi-demo",
                                             "config": "{not json"})  # fmt: skip
            assert bad_form.status_code == 422 and 'id="run-error"' in bad_form.text
            listed = c.get("/api/v1/trainers").json()
            names = {t["name"]: t for t in listed["trainers"]}
            assert {"command", "pretrain", "policy"} <= set(names)
            assert "mask_ratio" in names["pretrain"]["config_schema"]["properties"]
    finally:
        srv.proc.stop()


def test_a_nan_loss_stops_the_run_with_the_step(tmp_path):
    corrupt = umi_set(tmp_path / "nan" / "dataset.zarr.zip", episodes=2, nan_pose_at=5)
    runner = CliRunner()
    result = runner.invoke(app, ["train", "policy", "--dataset", str(corrupt.parent),
                                 "--set", "max_steps=50", "--set", "vit.image_size=32",
                                 "--set", "vit.patch_size=16", "--set", "vit.width=32",
                                 "--set", "vit.layers=1", "--set", "vit.heads=2",
                                 "--set", "down_dims=[32]", "--set", "frame_hz=10",
                                 "--data", str(tmp_path / "root")])  # fmt: skip
    assert result.exit_code == 1
    assert "loss is nan at step 1" in " ".join(result.output.split())
    (folder,) = (tmp_path / "root" / "runs").iterdir()
    assert "loss is nan at step 1" in (folder / "run.json").read_text()
