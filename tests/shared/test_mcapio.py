"""MCAP segments: round trip through the plain `mcap` reader, salvage of a cut file."""

from __future__ import annotations

import json
import os

import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from shared import topics
from shared.mcapio import (
    SegmentError,
    SegmentWriter,
    is_complete,
    read_episode_events,
    read_images,
    repair_segment,
    salvage,
    scan_segment,
)

T0 = 1_765_620_071_000_000_000


def _jpeg(i: int) -> bytes:
    return b"\xff\xd8" + i.to_bytes(4, "big") * 5000 + b"\xff\xd9"  # ~20 KB


def _write(path, n=100, flush_every=10, close=True):
    writer = SegmentWriter(path)
    for i in range(n):
        topic = topics.SYNC_IMAGE if i % 2 == 0 else topics.TACTILE_LEFT_IMAGE
        writer.write_image(topic, _jpeg(i), T0 + i * 16_000_000, T0 + i * 16_000_000 + 5)
        if i == 20:
            writer.write_episode_event(0, "start", T0 + i * 16_000_000)
        if i % flush_every == flush_every - 1:
            writer.flush()
    if close:
        writer.close()
    else:
        writer._file.close()  # noqa: SLF001  what a crash leaves: no summary, no footer
    return writer


def test_round_trip_with_plain_mcap_reader(tmp_path):
    path = tmp_path / "segment_0000.mcap"
    _write(path)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert {s.name for s in summary.schemas.values()} == {
            "foxglove.CompressedImage",
            "vitamin.EpisodeEvent",
        }
        assert summary.chunk_indexes and all(c.compression == "" for c in summary.chunk_indexes)
        images = list(reader.iter_decoded_messages(topics=[topics.SYNC_IMAGE]))
        assert len(images) == 50
        for i, (schema, _channel, message, decoded) in enumerate(images):
            assert schema.name == "foxglove.CompressedImage"
            assert (
                isinstance(decoded, CompressedImage) or type(decoded).__name__ == "CompressedImage"
            )
            assert decoded.data == _jpeg(2 * i) and decoded.format == "jpeg"
            assert decoded.timestamp.ToNanoseconds() == message.log_time == T0 + 2 * i * 16_000_000
            assert message.publish_time == message.log_time + 5
        f.seek(0)
        (event,) = list(make_reader(f).iter_messages(topics=[topics.EPISODE]))
        assert json.loads(event[2].data) == {"episode": 0, "event": "start"}
    assert [e.event for e in read_episode_events(path)] == ["start"]
    assert [f.jpeg for f in read_images(path, topics.TACTILE_LEFT_IMAGE)][:2] == [
        _jpeg(1),
        _jpeg(3),
    ]


def test_salvage_of_a_truncated_file_keeps_every_flushed_chunk(tmp_path):
    path = tmp_path / "segment_0000.mcap"
    _write(path, n=95, flush_every=10, close=False)  # 90 flushed, 5 in an open chunk
    assert not is_complete(path)
    with open(path, "r+b") as f:  # and the power cut tore the last bytes too
        f.truncate(os.path.getsize(path) - 100)
    stats, scan = scan_segment(path)
    assert not scan.complete and stats.messages >= 80
    out = tmp_path / "salvaged.mcap"
    report = salvage(path, out)
    assert is_complete(out) and not report.was_complete
    images = list(read_images(out))
    assert 80 <= len(images) <= 90 and [im.jpeg for im in images] == [
        _jpeg(i) for i in range(len(images))
    ]
    with open(out, "rb") as f:  # the plain reader (with its index) reads the salvaged file
        assert sum(1 for _ in make_reader(f).iter_messages()) == report.messages


def test_repair_keeps_the_original_and_refuses_non_mcap(tmp_path):
    path = tmp_path / "segment_0000.mcap"
    _write(path, n=40, close=False)
    original = path.read_bytes()
    report = repair_segment(path)
    assert report is not None and is_complete(path)
    assert (tmp_path / "segment_0000.mcap.damaged").read_bytes() == original
    assert repair_segment(path) is None  # already valid: untouched
    bad = tmp_path / "segment_0001.mcap"
    bad.write_bytes(b"not an mcap file at all" * 10)
    with pytest.raises(SegmentError, match="not an MCAP file"):
        repair_segment(bad)
    assert bad.read_bytes() == b"not an mcap file at all" * 10
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "segment_0000.mcap",
        "segment_0000.mcap.damaged",
        "segment_0001.mcap",
    ]


def test_writer_never_overwrites(tmp_path):
    path = tmp_path / "segment_0000.mcap"
    _write(path, n=2)
    with pytest.raises(FileExistsError):
        SegmentWriter(path)


def test_a_file_cut_before_its_header_repairs_to_an_empty_segment(tmp_path):
    for name, content in (("segment_0000.mcap", b""), ("segment_0001.mcap", b"\x89MCA")):
        path = tmp_path / name
        path.write_bytes(content)
        stats, scan = scan_segment(path)
        assert stats.messages == 0 and not scan.complete and "header" in scan.error
        report = repair_segment(path)
        assert report is not None and report.messages == 0
        assert is_complete(path) and list(read_images(path)) == []
        assert (tmp_path / f"{name}.damaged").read_bytes() == content
