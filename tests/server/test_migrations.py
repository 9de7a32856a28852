"""A newer server upgrades an older data root's catalog and keeps its rows."""

from __future__ import annotations

from sqlalchemy import inspect, text

from server.app import create_app
from server.catalog import Base, Catalog
from server.config import ServerSettings
from server.migrations import LATEST, migrate


def test_v1_catalog_is_upgraded_keeping_its_rows(tmp_path):
    url = f"sqlite:///{tmp_path / 'catalog.sqlite'}"
    old = Catalog(url)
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
    assert "meta_json" not in {c["name"] for c in inspect(old.engine).get_columns("files")}
    old.dispose()

    create_app(ServerSettings(data=tmp_path, database_url=url))  # a newer server starts

    new = Catalog(url)
    with new.engine.connect() as conn:
        assert conn.execute(text("SELECT MAX(version) FROM schema_version")).scalar() == LATEST
        assert conn.execute(text("SELECT name, meta_json FROM files")).all() == [
            ("GOPR0001.MP4", None)
        ]
        assert conn.execute(text("SELECT episodes FROM sessions")).scalar() == 2
    assert migrate(new.engine) == LATEST  # applying again changes nothing
    new.dispose()


def test_migrated_schema_matches_the_models(tmp_path):
    catalog = Catalog(f"sqlite:///{tmp_path / 'c.sqlite'}")
    catalog.migrate()
    insp = inspect(catalog.engine)
    for table in Base.metadata.sorted_tables:
        have = {c["name"] for c in insp.get_columns(table.name)}
        assert have == {c.name for c in table.columns}, table.name
    catalog.dispose()


def test_sqlite_catalog_is_in_wal_mode(tmp_path):
    catalog = Catalog(f"sqlite:///{tmp_path / 'c.sqlite'}")
    catalog.migrate()
    with catalog.engine.connect() as conn:
        assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
    catalog.dispose()
