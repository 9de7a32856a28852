"""Fixtures for the server tests: a real server process on a fresh data root."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from server.demo_support import LiveServer, live_server


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[LiveServer]:
    srv = live_server(tmp_path_factory.mktemp("srv"))
    yield srv
    srv.proc.stop()
