"""Bad input: what is missing is named, no valid episode is an error, an existing --out is
kept without --force, and a kill mid-export leaves nothing at --out."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import zipfile

import pytest

from server.exports.errors import ExportError
from server.exports.run import PARTIAL, export_sessions
from server.pipeline import derived
from synth.processed_session import write_filter

from .conftest import OPTIONS

IN_PROCESS = OPTIONS.model_copy(update={"workers": 1})  # no worker start-up: faster here


def _export(session, fmt, out, **kw):
    return export_sessions([session.session_dir], fmt, out, options=IN_PROCESS, **kw)


def test_missing_slam_and_filter_are_named(private, tmp_path):
    (private.derived / derived.SLAM_TRAJECTORY_CSV).unlink()
    (private.derived / derived.FILTER_JSON).unlink()
    out = tmp_path / "out"
    with pytest.raises(ExportError) as info:
        _export(private, "umi", out / "d.zarr.zip")
    msg = str(info.value)
    assert f"session {private.session_id}" in msg
    assert "derived/slam/camera_trajectory.csv (SLAM has not run or was refused)" in msg
    assert "derived/filter.json (the filter has not run)" in msg
    assert not out.exists()  # nothing begun


def test_pretrain_needs_neither_slam_nor_filter(private, tmp_path):
    (private.derived / derived.SLAM_TRAJECTORY_CSV).unlink()
    (private.derived / derived.FILTER_JSON).unlink()
    result = _export(private, "pretrain", tmp_path / "p.zarr.zip")
    assert result.provenance.stats.episodes == 3


def test_no_valid_episode_is_an_error(private, tmp_path):
    private.invalid = {0, 1, 2}
    write_filter(private)
    with pytest.raises(ExportError, match="no valid episode to export"):
        _export(private, "lerobot", tmp_path / "lr")
    assert not (tmp_path / "lr").exists()


def test_unknown_session_and_format(private, tmp_path):
    with pytest.raises(ExportError, match="unknown export format 'hdf5'"):
        _export(private, "hdf5", tmp_path / "x")
    with pytest.raises(ExportError, match="no such session"):
        export_sessions([tmp_path / "sessions" / "nope"], "umi", tmp_path / "x")


def test_existing_out_needs_force(private, tmp_path):
    out = tmp_path / "out" / "p.zarr.zip"
    out.parent.mkdir()
    out.write_bytes(b"an older dataset")
    with pytest.raises(ExportError, match="exists"):
        _export(private, "pretrain", out)
    assert out.read_bytes() == b"an older dataset"
    _export(private, "pretrain", out, force=True)
    assert zipfile.is_zipfile(out)
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name, f"{out.name}.provenance.json"]


def test_cli_fails_with_one_line_reason(private, tmp_path):
    (private.derived / derived.FILTER_JSON).unlink()
    root = private.session_dir.parent.parent
    run = subprocess.run(
        [sys.executable, "-m", "server.cli", "export", "--data", str(root), "--format", "umi",
         "--out", str(tmp_path / "d.zarr.zip"), private.session_id],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert run.returncode == 1
    assert run.stderr.strip().startswith("error:") and "derived/filter.json" in run.stderr
    assert len(run.stderr.strip().splitlines()) <= 3  # one reason (wrapped by the console)


def test_kill_mid_export_leaves_nothing_at_out(private, tmp_path):
    root = private.session_dir.parent.parent
    out = tmp_path / "exports" / "p.zarr.zip"
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "export", "--data", str(root), "--format",
         "pretrain", "--workers", "1", "--out", str(out), private.session_id],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        partial = []
        while time.monotonic() < deadline and proc.poll() is None:
            partial = list(out.parent.glob(f".{out.name}{PARTIAL}*/{out.name}"))
            if partial and partial[0].stat().st_size > 200_000:
                break  # images are being written
            time.sleep(0.05)
        assert partial and proc.poll() is None, "the export ended before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert not out.exists()
    assert not (out.parent / f"{out.name}.provenance.json").exists()
    assert list(out.parent.glob(f".{out.name}{PARTIAL}*"))  # the killed one's scratch
    _export(private, "pretrain", out)  # a later export removes it
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name, f"{out.name}.provenance.json"]
