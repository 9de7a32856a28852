"""Ordered schema migrations: a newer server upgrades an older data root's catalog.

Each step is frozen DDL for the version it introduces (tables as they were then, never
today's models), portable across SQLAlchemy dialects, recorded in `schema_version`. Steps
run in one transaction each.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from sqlalchemy import (
    BigInteger,
    Column,
    Connection,
    Float,
    ForeignKey,
    Integer,
    MetaData,
    String,
    Table,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy.engine import Engine

log = logging.getLogger(__name__)


def _v1(conn: Connection) -> None:
    """Tokens, sessions, files, uploads, jobs: the tables as version 1 had them."""
    md = MetaData()
    Table(
        "tokens", md,
        Column("id", String(32), primary_key=True),
        Column("kind", String(16), nullable=False),
        Column("name", String(64), nullable=False),
        Column("secret_sha256", String(64), nullable=False),
        Column("created_at", Float, nullable=False),
        Column("revoked_at", Float),
    )  # fmt: skip
    Table(
        "sessions", md,
        Column("id", String(96), primary_key=True),
        Column("device_id", String(64), nullable=False, index=True),
        Column("started_at", String(40), nullable=False),
        Column("ended_at", String(40)),
        Column("duration_s", Float),
        Column("episodes", Integer, nullable=False),
        Column("status", String(16), nullable=False),
        Column("created_at", Float, nullable=False),
        Column("updated_at", Float, nullable=False),
    )  # fmt: skip
    Table(
        "files", md,
        Column("id", Integer, primary_key=True, autoincrement=True),
        Column("session_id", String(96), ForeignKey("sessions.id"), nullable=False, index=True),
        Column("kind", String(16), nullable=False),
        Column("name", String(96), nullable=False),
        Column("bytes", BigInteger, nullable=False),
        Column("expected_sha256", String(64)),
        Column("sha256", String(64)),
        Column("state", String(16), nullable=False),
        Column("accepted_at", Float),
        UniqueConstraint("session_id", "kind", "name"),
    )  # fmt: skip
    Table(
        "uploads", md,
        Column("id", String(32), primary_key=True),
        Column("session_id", String(96), nullable=False, index=True),
        Column("kind", String(16), nullable=False),
        Column("name", String(96), nullable=False),
        Column("length", BigInteger, nullable=False),
        Column("offset", BigInteger, nullable=False),
        Column("state", String(16), nullable=False),
        Column("error", Text),
        Column("token_id", String(32), nullable=False),
        Column("created_at", Float, nullable=False),
        Column("updated_at", Float, nullable=False),
    )  # fmt: skip
    Table(
        "jobs", md,
        Column("id", Integer, primary_key=True, autoincrement=True),
        Column("kind", String(32), nullable=False),
        Column("session_id", String(96), index=True),
        Column("state", String(16), nullable=False, index=True),
        Column("progress", Float, nullable=False),
        Column("message", Text, nullable=False),
        Column("attempts", Integer, nullable=False),
        Column("max_attempts", Integer, nullable=False),
        Column("lease_until", Float),
        Column("error", Text),
        Column("created_at", Float, nullable=False),
        Column("started_at", Float),
        Column("finished_at", Float),
    )  # fmt: skip
    md.create_all(conn)


# v2: GoPro metadata (model, firmware, timecode, ...) read with PyAV, kept per file.
_V2 = ["ALTER TABLE files ADD COLUMN meta_json TEXT"]
# v3: a job's parameters (an export's sessions and format, a training run's config), JSON.
_V3 = ["ALTER TABLE jobs ADD COLUMN params_json TEXT"]
# v4: the process running a job ("host:pid"), so a cancelled job's worker can be stopped;
# who checks a GoPro file and until when, so a server start releases only abandoned checks.
_V4 = [
    "ALTER TABLE jobs ADD COLUMN worker VARCHAR(64)",
    "ALTER TABLE files ADD COLUMN check_until FLOAT",
    "ALTER TABLE files ADD COLUMN checked_by VARCHAR(64)",
]


def _ddl(statements: list[str]) -> Callable[[Connection], None]:
    def step(conn: Connection) -> None:
        for sql in statements:
            conn.execute(text(sql))

    return step


MIGRATIONS: list[tuple[int, str, Callable[[Connection], None]]] = [
    (1, "tokens, sessions, files, uploads, jobs", _v1),
    (2, "GoPro metadata per file", _ddl(_V2)),
    (3, "job parameters", _ddl(_V3)),
    (4, "job workers, check leases", _ddl(_V4)),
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
