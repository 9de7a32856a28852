"""`meta/episodes/` rolls over as LeRobot 0.4's `_save_episode_metadata` does: rows written
10 at a time, a new file (a new chunk every `chunks_size` files) once the current one
exists and would pass `data_files_size_in_mb`; every row names the file it is in."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from server.exports.lerobot import EPISODES_PATH, _episode_row, write_episodes
from server.exports.spec import ExportOptions

KEY = "observation.images.gopro"


def _rows(lengths: list[int]) -> list[dict]:
    """Rows as the export makes them (data and video locations included)."""
    rows, start = [], 0
    for i, n in enumerate(lengths):
        row = _episode_row(i, n, start, "fold the cloth")
        row |= {
            "data/chunk_index": 0,
            "data/file_index": i,
            f"videos/{KEY}/chunk_index": 0,
            f"videos/{KEY}/file_index": 0,
            f"videos/{KEY}/from_timestamp": start / 60,
            f"videos/{KEY}/to_timestamp": (start + n) / 60,
        }
        rows.append(row)
        start += n
    return rows


def _files(root: Path) -> dict[tuple[int, int], list[dict]]:
    out = {}
    for path in sorted((root / "meta" / "episodes").rglob("*.parquet")):
        chunk = int(path.parent.name.removeprefix("chunk-"))
        file = int(path.stem.removeprefix("file-"))
        assert path == root / EPISODES_PATH.format(chunk_index=chunk, file_index=file)
        out[(chunk, file)] = pq.read_table(path).to_pylist()
    return out


def test_a_tiny_limit_rolls_over_every_ten_episodes_and_chunk(tmp_path):
    options = ExportOptions(data_files_size_in_mb=1e-6, chunks_size=2)
    rows = _rows([30 + i for i in range(25)])
    write_episodes(tmp_path, rows, options)
    files = _files(tmp_path)
    # LeRobot checks the size only once the file exists, after its first 10 rows
    assert {k: len(v) for k, v in files.items()} == {(0, 0): 10, (0, 1): 10, (1, 0): 5}
    read = [r for k in sorted(files) for r in files[k]]
    assert [r["episode_index"] for r in read] == list(range(25))
    for (chunk, file), in_file in files.items():
        for r in in_file:
            assert (r["meta/episodes/chunk_index"], r["meta/episodes/file_index"]) == (chunk, file)
    # the rows are otherwise the export's, in order, frames contiguous across files
    assert read == rows
    ends = [r["dataset_to_index"] for r in read]
    assert [r["dataset_from_index"] for r in read] == [0, *ends[:-1]]


def test_the_default_limit_keeps_one_file(tmp_path):
    rows = _rows([300] * 25)
    write_episodes(tmp_path, rows, ExportOptions())
    files = _files(tmp_path)
    assert list(files) == [(0, 0)] and len(files[(0, 0)]) == 25


def test_the_size_rule_is_lerobots(tmp_path):
    """Before episode k, LeRobot compares the current file's size S (its writer's first 10
    rows) plus S / (k - 1) * the episode's frames with the limit: with the limit at S + S/9
    * 1000, a 30-frame episode 10 stays in file 0 and a 3000-frame episode 11 moves on."""
    rows = _rows([30] * 11 + [3000])
    first = pa.Table.from_pylist(rows[:10])
    probe = tmp_path / "probe.parquet"
    with pq.ParquetWriter(probe, first.schema, compression="snappy", use_dictionary=True) as w:
        w.write_table(first)
        size = probe.stat().st_size / 1024**2  # what LeRobot sees: the footer is not written
    options = ExportOptions(data_files_size_in_mb=size + size / 9 * 1000)
    write_episodes(tmp_path / "out", rows, options)
    files = _files(tmp_path / "out")
    assert {k: len(v) for k, v in files.items()} == {(0, 0): 11, (0, 1): 1}
    assert files[(0, 1)][0]["episode_index"] == 11
