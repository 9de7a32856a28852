"""Fixtures for the server tests: a real server process on a fresh data root."""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterator
from contextlib import contextmanager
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


CATALOGS = ["sqlite", "postgresql"]


@contextmanager
def server_on(
    catalog: str, tmp: Path, request, env: dict[str, str] | None = None, module="server.cli"
) -> Iterator[LiveServer]:
    """A live server whose catalog is SQLite (in its data root) or a fresh PostgreSQL
    database (tests/conftest.py's server); VITAMIN_DATABASE_URL is then set in this process
    too, for the tokens it mints and the CLI it runs."""
    env = dict(env or {})
    mp = pytest.MonkeyPatch()
    if catalog == "postgresql":
        env["VITAMIN_DATABASE_URL"] = request.getfixturevalue("postgres").new_database()
        mp.setenv("VITAMIN_DATABASE_URL", env["VITAMIN_DATABASE_URL"])
    try:
        live = live_server(tmp, env=env, module=module)
        try:
            yield live
        finally:
            live.proc.stop()
    finally:
        mp.undo()


@pytest.fixture(scope="module", params=CATALOGS)
def server_any_catalog(request, tmp_path_factory) -> Iterator[LiveServer]:
    """`server`, once on SQLite and once on PostgreSQL."""
    with server_on(request.param, tmp_path_factory.mktemp("srv"), request) as live:
        yield live
