"""Ordered schema migrations: a newer server upgrades an older data root's catalog.

Each step is frozen DDL for the version it introduces (never `create_all` of today's
models), recorded in `schema_version`. Steps run in one transaction each.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from sqlalchemy import Connection, text
from sqlalchemy.engine import Engine

log = logging.getLogger(__name__)

_V1 = [
    """CREATE TABLE tokens (
        id VARCHAR(32) PRIMARY KEY, kind VARCHAR(16) NOT NULL, name VARCHAR(64) NOT NULL,
        secret_sha256 VARCHAR(64) NOT NULL, created_at FLOAT NOT NULL, revoked_at FLOAT)""",
    """CREATE TABLE sessions (
        id VARCHAR(96) PRIMARY KEY, device_id VARCHAR(64) NOT NULL,
        started_at VARCHAR(40) NOT NULL, ended_at VARCHAR(40), duration_s FLOAT,
        episodes INTEGER NOT NULL, status VARCHAR(16) NOT NULL,
        created_at FLOAT NOT NULL, updated_at FLOAT NOT NULL)""",
    "CREATE INDEX ix_sessions_device_id ON sessions (device_id)",
    """CREATE TABLE files (
        id INTEGER PRIMARY KEY AUTOINCREMENT, session_id VARCHAR(96) NOT NULL
        REFERENCES sessions (id), kind VARCHAR(16) NOT NULL, name VARCHAR(96) NOT NULL,
        bytes BIGINT NOT NULL, expected_sha256 VARCHAR(64), sha256 VARCHAR(64),
        state VARCHAR(16) NOT NULL, accepted_at FLOAT, UNIQUE (session_id, kind, name))""",
    "CREATE INDEX ix_files_session_id ON files (session_id)",
    """CREATE TABLE uploads (
        id VARCHAR(32) PRIMARY KEY, session_id VARCHAR(96) NOT NULL, kind VARCHAR(16) NOT NULL,
        name VARCHAR(96) NOT NULL, length BIGINT NOT NULL, "offset" BIGINT NOT NULL,
        state VARCHAR(16) NOT NULL, error TEXT, token_id VARCHAR(32) NOT NULL,
        created_at FLOAT NOT NULL, updated_at FLOAT NOT NULL)""",
    "CREATE INDEX ix_uploads_session_id ON uploads (session_id)",
    """CREATE TABLE jobs (
        id INTEGER PRIMARY KEY AUTOINCREMENT, kind VARCHAR(32) NOT NULL,
        session_id VARCHAR(96), state VARCHAR(16) NOT NULL, progress FLOAT NOT NULL,
        message TEXT NOT NULL, attempts INTEGER NOT NULL, max_attempts INTEGER NOT NULL,
        lease_until FLOAT, error TEXT, created_at FLOAT NOT NULL, started_at FLOAT,
        finished_at FLOAT)""",
    "CREATE INDEX ix_jobs_session_id ON jobs (session_id)",
    "CREATE INDEX ix_jobs_state ON jobs (state)",
]

# v2: GoPro metadata (model, firmware, timecode, ...) read with PyAV, kept per file.
_V2 = ["ALTER TABLE files ADD COLUMN meta_json TEXT"]


def _ddl(statements: list[str]) -> Callable[[Connection], None]:
    def step(conn: Connection) -> None:
        for sql in statements:
            conn.execute(text(sql))

    return step


MIGRATIONS: list[tuple[int, str, Callable[[Connection], None]]] = [
    (1, "tokens, sessions, files, uploads, jobs", _ddl(_V1)),
    (2, "GoPro metadata per file", _ddl(_V2)),
]
LATEST = MIGRATIONS[-1][0]


def current_version(conn: Connection) -> int:
    conn.execute(text("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL)"))
    row = conn.execute(text("SELECT MAX(version) FROM schema_version")).scalar()
    return int(row or 0)


def migrate(engine: Engine, target: int = LATEST) -> int:
    """Apply every step above the catalog's version up to `target`; returns the version."""
    with engine.begin() as conn:
        version = current_version(conn)
    for number, description, step in MIGRATIONS:
        if version < number <= target:
            with engine.begin() as conn:
                step(conn)
                conn.execute(
                    text("INSERT INTO schema_version (version) VALUES (:v)"), {"v": number}
                )
            log.info("catalog migrated to version %d (%s)", number, description)
            version = number
    return version
