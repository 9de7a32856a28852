"""One processed synthetic session for the export tests, and its exports (made once)."""

from __future__ import annotations

import pytest

for _module in ("zarr", "imagecodecs", "pyarrow", "pandas"):
    pytest.importorskip(_module, reason="the export extra is not installed (pip install .[export])")

from server.exports.run import export_sessions  # noqa: E402
from server.exports.spec import ExportOptions  # noqa: E402
from synth.processed_session import build_processed_session, copy_processed_session  # noqa: E402

# small images and a fast JPEG XL effort keep the tests quick; the layout is the same
OPTIONS = ExportOptions(
    image_size=(96, 96), tactile_size=(64, 64), workers=2, jpegxl_effort=3, min_episode_frames=24
)
LOST = tuple(range(700, 720))  # SLAM lost 20 frames inside episode 1


@pytest.fixture(scope="session")
def processed(tmp_path_factory):
    return build_processed_session(tmp_path_factory.mktemp("processed"), lost_frames=LOST)


@pytest.fixture
def private(processed, tmp_path):
    """A copy of the processed session to break."""
    return copy_processed_session(processed, tmp_path / "root")


@pytest.fixture(scope="session")
def exports(processed, tmp_path_factory):
    out = tmp_path_factory.mktemp("exports")
    return {
        name: export_sessions([processed.session_dir], name, out / target, options=OPTIONS)
        for name, target in (("umi", "d.zarr.zip"), ("pretrain", "p.zarr.zip"), ("lerobot", "lr"))
    }
