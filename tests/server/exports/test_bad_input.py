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


def _tree(root):
    return sorted((p.relative_to(root).as_posix(), p.stat().st_size)
                  for p in root.rglob("*") if p.is_file())  # fmt: skip


def _export_cli(root, fmt, out, session_id):
    return [sys.executable, "-m", "server.cli", "export", "--data", str(root), "--format", fmt,
            "--workers", "1", "--out", str(out), session_id]  # fmt: skip


def _one_line_reason(run, reason):
    assert run.returncode == 1, run.stderr[-2000:]
    lines = run.stderr.strip().splitlines()
    assert len(lines) <= 2 and lines[0].startswith("error:"), run.stderr[-2000:]
    assert reason in run.stderr and "nothing was kept" in run.stderr


@pytest.mark.parametrize("fmt", ["pretrain", "lerobot"])
def test_a_file_size_limit_mid_export_leaves_nothing(private, tmp_path, fmt):
    """RLIMIT_FSIZE in the child (SIGXFSZ is ignored by Python, so writes fail with EFBIG,
    as on a FAT32 disk): the spool fits, a dataset file does not."""
    import resource

    root = private.session_dir.parent.parent
    out = root / "exports" / ("p.zarr.zip" if fmt == "pretrain" else "lr")
    limit = {"pretrain": 1_000_000, "lerobot": 30_000}[fmt]  # lerobot: its parquet file
    before = _tree(root)
    run = subprocess.run(
        _export_cli(root, fmt, out, private.session_id), capture_output=True, text=True,
        timeout=120, preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit)),
    )  # fmt: skip
    _one_line_reason(run, "too large")
    assert not out.exists()
    assert list(out.parent.iterdir()) == []  # no partial folder, no provenance
    assert _tree(root) == before  # the sessions untouched


def test_a_full_disk_mid_export_leaves_nothing(private, tmp_path):
    """A real ENOSPC: a small tmpfs on the data root's exports/ in a private mount namespace
    (root only; the mounts end with the child)."""
    root = private.session_dir.parent.parent
    exports = root / "exports"
    exports.mkdir()
    probe = subprocess.run(["unshare", "--mount", "sh", "-c",
                            f"mount -t tmpfs -o size=64k tmpfs {exports}"],
                           capture_output=True)  # fmt: skip
    if probe.returncode != 0:
        pytest.skip("no private mount namespace with tmpfs here (needs root and unshare)")
    before = _tree(root)
    commands = []
    # pretrain: its tactile spool (0.4 MB) fits in 1 MB, its zip does not; lerobot: its
    # spool, parquet and videos together (about 0.7 MB) do not fit in 0.4 MB
    for fmt, name, size in (("pretrain", "p.zarr.zip", "1m"), ("lerobot", "lr", "400k")):
        cli = " ".join(_export_cli(root, fmt, exports / name, private.session_id))
        commands += [f"mount -t tmpfs -o size={size} tmpfs {exports}",
                     f"{cli} 2>{tmp_path / fmt}.err; echo {fmt}=$?",
                     f"echo {fmt}_left=$(ls -A {exports} | wc -l)",
                     f"umount {exports}"]  # fmt: skip
    script = "; ".join(commands)
    run = subprocess.run(["unshare", "--mount", "sh", "-c", script], capture_output=True,
                         text=True, timeout=240)  # fmt: skip
    assert run.returncode == 0, run.stderr
    for fmt in ("pretrain", "lerobot"):
        assert f"{fmt}=1" in run.stdout
        err = (tmp_path / f"{fmt}.err").read_text()
        lines = err.strip().splitlines()
        assert len(lines) <= 2 and lines[0].startswith("error:"), err[-2000:]
        assert "disk full" in err and "nothing was kept" in err
        assert f"{fmt}_left=0" in run.stdout  # nothing at --out, no partial folder
    assert _tree(root) == before
