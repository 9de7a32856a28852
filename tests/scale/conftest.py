"""A local Ray instance for the scale tests (the PostgreSQL server is in tests/conftest.py)."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest


@pytest.fixture(scope="module")  # Ray's processes go when the module's tests are done
def ray_cluster() -> Iterator[str]:
    """A local Ray instance with 2 CPUs on a temporary directory; its GCS address."""
    ray = pytest.importorskip("ray", reason="the scale extra is not installed (.[scale])")
    temp = Path(tempfile.mkdtemp(prefix="vitamin-ray-"))  # short: Ray's socket paths
    here = str(Path(__file__).resolve().parent)  # rayhelpers.py, for the workers
    path = os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p)
    ray.init(
        num_cpus=2,
        _temp_dir=str(temp),
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": {"PYTHONPATH": path}},
    )
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)
