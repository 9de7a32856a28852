"""Fixtures for the server tests: a real server process on a fresh data root."""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

from synth.live import LiveServer, live_server

HERE = Path(__file__).resolve().parent


def load_helper(name: str) -> ModuleType:
    """Import a helper module of this folder (tests are not packages: importlib mode)."""
    spec = importlib.util.spec_from_file_location(f"_vitamin_test_{name}", HERE / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def tus() -> ModuleType:
    return load_helper("tus_helpers")


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[LiveServer]:
    srv = live_server(tmp_path_factory.mktemp("srv"))
    yield srv
    srv.proc.stop()
