"""The catalog, its migrations and the job queue on SQLite and on a real PostgreSQL server."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
from sqlalchemy import inspect, select, text

from server.catalog import Base, Catalog, Job
from server.jobs import EmbeddedExecutor, claim_next, enqueue
from server.migrations import LATEST, migrate
from server.storage import DataRoot

HELPERS = Path(__file__).resolve().parents[1] / "server"  # jobhelpers.py: test job kinds

KINDS = {"steps": "jobhelpers:steps", "fails": "jobhelpers:fails",
         "crash_once": "jobhelpers:crash_once"}  # fmt: skip


def test_v1_catalog_is_upgraded_keeping_its_rows(database_url):
    old = Catalog(database_url)
    assert migrate(old.engine, target=1) == 1
    with old.engine.begin() as conn:
        conn.execute(text(
            "INSERT INTO sessions (id, device_id, started_at, episodes, status, created_at, "
            "updated_at) VALUES ('pi-a-1', 'pi-a', '2026-01-01T00:00:00Z', 2, 'verified', 0, 0)"
        ))  # fmt: skip
        conn.execute(text(
            "INSERT INTO files (session_id, kind, name, bytes, state) "
            "VALUES ('pi-a-1', 'gopro', 'GOPR0001.MP4', 10, 'accepted')"
        ))  # fmt: skip
    old.dispose()
    new = Catalog(database_url)
    assert new.migrate() == LATEST
    with new.engine.connect() as conn:
        assert conn.execute(text("SELECT MAX(version) FROM schema_version")).scalar() == LATEST
        assert conn.execute(text("SELECT name, meta_json FROM files")).all() == [
            ("GOPR0001.MP4", None)
        ]
    assert new.migrate() == LATEST  # applying again changes nothing
    insp = inspect(new.engine)
    for table in Base.metadata.sorted_tables:
        have = {c["name"] for c in insp.get_columns(table.name)}
        assert have == {c.name for c in table.columns}, table.name
    new.dispose()


def test_servers_starting_together_migrate_once(database_url):
    """Three servers open an empty catalog at the same moment: one migrates, all agree."""
    catalogs = [Catalog(database_url) for _ in range(3)]
    start = threading.Barrier(len(catalogs))
    versions: list[int] = []

    def open_catalog(catalog: Catalog) -> None:
        start.wait()
        versions.append(catalog.migrate())

    threads = [threading.Thread(target=open_catalog, args=(c,)) for c in catalogs]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert versions == [LATEST] * len(catalogs)
    with catalogs[0].engine.connect() as conn:
        recorded = conn.execute(text("SELECT version FROM schema_version ORDER BY version"))
        assert [v for (v,) in recorded] == list(range(1, LATEST + 1))
    for c in catalogs:
        c.dispose()


@pytest.fixture()
def executor_on(database_url, tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(HELPERS))  # spawned workers inherit sys.path
    root = DataRoot(tmp_path / "root").init()
    catalog = Catalog(database_url)
    catalog.migrate()
    executor = EmbeddedExecutor(catalog, root, KINDS, workers=2, lease_s=3.0, poll_s=0.2)
    executor.start()
    yield catalog
    executor.stop()
    catalog.dispose()


def _wait_final(catalog: Catalog, job_id: int, timeout_s: float = 120.0) -> Job:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with catalog.session() as s:
            job = s.get(Job, job_id)
            if job.state in ("done", "failed"):
                return job
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} did not finish")


def test_job_queue_runs_fails_and_retries(executor_on):
    catalog = executor_on
    with catalog.session() as s:
        ids = [enqueue(s, kind, None).id for kind in ("steps", "fails")]
    steps, fails = (_wait_final(catalog, i) for i in ids)
    with catalog.session() as s:  # alone: a crash takes the pool's other jobs down too
        crash_id = enqueue(s, "crash_once", None).id
    crash = _wait_final(catalog, crash_id)
    assert (steps.state, steps.progress, steps.message, steps.attempts) == (
        "done", 1.0, "all steps done", 1)  # fmt: skip
    assert fails.state == "failed" and fails.error.startswith("ValueError")
    assert (crash.state, crash.message, crash.attempts) == ("done", "survived", 2)


def test_concurrent_claimers_take_each_job_once(database_url):
    """Four claimers, each with its own engine (as separate server processes have), race for
    40 jobs: every job is claimed by exactly one of them, once."""
    setup = Catalog(database_url)
    setup.migrate()
    with setup.session() as s:
        queued = {enqueue(s, "steps", f"s{i}").id for i in range(40)}
    claims: list[list[int]] = [[] for _ in range(4)]
    start = threading.Barrier(4)

    def claimer(mine: list[int]) -> None:
        catalog = Catalog(database_url)
        start.wait()
        while (job_id := claim_next(catalog, 60.0)) is not None:
            mine.append(job_id)
        catalog.dispose()

    threads = [threading.Thread(target=claimer, args=(c,)) for c in claims]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    taken = [j for c in claims for j in c]
    assert sorted(taken) == sorted(queued)  # all claimed, none twice
    with setup.session() as s:
        assert set(s.scalars(select(Job.attempts))) == {1}
    setup.dispose()
