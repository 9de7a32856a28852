"""The tactile spool: frame k of a stream is its k-th frame in time order, whatever order
the MCAP stores the frames in (one pass when stored in time order, two when not)."""

from __future__ import annotations

import numpy as np
import pytest

from server.exports.frames import spool_frames
from shared.mcapio import SegmentWriter
from shared.topics import STREAM_TOPICS

LEFT = "tactile_left"


def _write(raw, segments: list[list[int]]) -> None:
    raw.mkdir()
    for i, times in enumerate(segments):
        w = SegmentWriter(raw / f"segment_{i:04d}.mcap")
        for t in times:
            w.write_image(STREAM_TOPICS[LEFT], f"frame at {t}".encode(), t, t)
            w.write_image(STREAM_TOPICS["tactile_right"], b"other finger", t, t)
        w.close()


@pytest.mark.parametrize(
    "segments",
    [
        [[100, 200, 200, 300], [400, 500]],  # the recorder's order (equal times kept)
        [[300, 100, 500], [200, 400, 200]],  # out of time order, across segments
    ],
)
def test_spooled_frame_k_is_the_kth_in_time_order(tmp_path, segments):
    _write(tmp_path / "raw", segments)
    order = np.sort(np.concatenate(segments))
    wanted = {0, 2, 3, 5}
    offsets = spool_frames(tmp_path / "raw", tmp_path / "spool", {LEFT: wanted})
    assert offsets[LEFT].keys() == wanted
    data = (tmp_path / "spool").read_bytes()
    for k, (off, length) in offsets[LEFT].items():
        assert data[off : off + length] == f"frame at {order[k]}".encode()
