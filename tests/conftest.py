"""Fixtures every test folder may use, among them a real PostgreSQL server: Debian's
binaries, started on a temporary directory and a free port, torn down at the end. Skips
without the binaries (fails under CI)."""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import tempfile
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
# Real files recorded by others, beside the repository (read-only in CI).
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


# The longest test files (a minute or more each on 2 cores), run first: `make test` runs two
# pytest-xdist workers a file at a time, and a long file left for the end would keep one
# worker busy while the other has nothing left to do.
LONG_FILES = (  # longest first (pytest --durations=0, summed per file)
    "tests/server/pipeline/test_slam.py",
    "tests/server/pipeline/test_sync.py",
    "tests/server/trainers/test_learning.py",
    "tests/server/trainers/test_runs.py",
    "tests/scale/test_ray_executor.py",
    "tests/scale/test_two_servers.py",
    "tests/server/test_schemathesis.py",
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(LONG_FILES)}
    root = config.rootpath
    items.sort(key=lambda item: rank.get(item.path.relative_to(root).as_posix(), len(rank)))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.fail(f"real test data not found at {SHARED_DATA} (the ../shared/data folder)")
    return SHARED_DATA


CHROMIUM = Path("/usr/bin/chromium")  # Debian's package (`make browser`)
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


@pytest.fixture(scope="session")
def browser():
    """Real headless Chromium driven by Playwright; skips without it, fails under CI."""
    if not CHROMIUM.exists():
        if os.environ.get("CI"):
            pytest.fail(f"{CHROMIUM} is missing (install Debian's chromium: make browser)")
        pytest.skip(f"{CHROMIUM} is missing; `make browser` installs Debian's chromium")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        yield b
        b.close()


def _pg_bin() -> Path | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"))
    return Path(found[-1]).parent if found else None


def _missing(reason: str) -> None:
    if os.environ.get("CI"):
        pytest.fail(reason)
    pytest.skip(reason)


@dataclass
class PostgresServer:
    port: int
    user: str = "vitamin"

    def url(self, database: str = "postgres") -> str:
        return f"postgresql+psycopg://{self.user}@127.0.0.1:{self.port}/{database}"

    def new_database(self) -> str:
        """A fresh, empty database; its SQLAlchemy URL."""
        import psycopg

        name = f"t_{uuid.uuid4().hex[:12]}"
        dsn = f"host=127.0.0.1 port={self.port} user={self.user} dbname=postgres"
        with psycopg.connect(dsn, autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)


def _as_owner(cmd: list[str], owner: str | None) -> list[str]:
    return ["runuser", "-u", owner, "--", *cmd] if owner else cmd


@pytest.fixture(scope="session")
def postgres() -> Iterator[PostgresServer]:
    bindir = _pg_bin()
    if bindir is None:
        _missing("PostgreSQL binaries missing (apt-get install postgresql: make postgres)")
    pytest.importorskip("psycopg", reason="the scale extra is not installed (pip install .[scale])")
    # postgres refuses to run as root: the cluster belongs to the `postgres` user then.
    owner = "postgres" if os.geteuid() == 0 else None
    if owner and shutil.which("runuser") is None:
        _missing("running as root without runuser: cannot start PostgreSQL as postgres")
    # Not under pytest's tmp folder: that one is private to the user running the tests.
    base = Path(tempfile.mkdtemp(prefix="vitamin-pg-"))
    data = base / "data"
    if owner:
        shutil.chown(base, owner)
    from synth.live import free_port

    server = PostgresServer(free_port())
    subprocess.run(
        _as_owner(
            [str(bindir / "initdb"), "-D", str(data), "-U", server.user, "--auth=trust",
             "--no-sync", "-E", "UTF8"],
            owner,
        ),
        check=True, capture_output=True,
    )  # fmt: skip
    opts = f"-p {server.port} -k {base} -c listen_addresses=127.0.0.1 -c fsync=off"
    subprocess.run(
        _as_owner(
            [str(bindir / "pg_ctl"), "-D", str(data), "-o", opts, "-l", str(base / "log"),
             "-w", "start"],
            owner,
        ),
        check=True, capture_output=True,
    )  # fmt: skip
    try:
        yield server
    finally:
        subprocess.run(
            _as_owner([str(bindir / "pg_ctl"), "-D", str(data), "-m", "fast", "-w", "stop"], owner),
            capture_output=True,
        )
        shutil.rmtree(base, ignore_errors=True)


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path) -> str:
    """A fresh, empty catalog database on each dialect the server supports."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'catalog.sqlite'}"
    return request.getfixturevalue("postgres").new_database()
