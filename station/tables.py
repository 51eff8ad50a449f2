"""The queue's tables (``jobs``, ``flags``, ``devices``, ``skus``: SQLAlchemy models), the job
states, the API's view of a job row, and the engine that opens (and upgrades) the database.
The reads and writes of the queue are `station.db.Store`'s.
"""
from __future__ import annotations

import functools
import logging
import time
from typing import Any

from sqlalchemy import JSON, Float, Integer, String, Text, create_engine, event, inspect, text
from sqlalchemy.engine import Engine
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

STATES = ("queued", "capturing", "reconstructing", "classifying", "measuring", "modeling",
          "done", "needs_review", "failed", "rejected")
ACTIVE_STATES = ("capturing", "reconstructing", "classifying", "measuring", "modeling")
FINAL_STATES = ("done", "needs_review", "failed", "rejected")


def now() -> float:
    return time.time()


@functools.lru_cache(maxsize=4096)
def _day(days: int) -> str:
    return time.strftime("%Y-%m-%d", time.gmtime(days * 86400))


def iso(t: float | None) -> str | None:
    """ISO 8601 UTC with milliseconds (``2026-01-31T12:00:00.123+00:00``); cheap, as the job
    list formats four of them per job."""
    if t is None:
        return None
    sec, ms = divmod(int(t * 1000 + 0.5), 1000)
    days, r = divmod(sec, 86400)
    h, r = divmod(r, 3600)
    m, s = divmod(r, 60)
    return f"{_day(days)}T{h:02d}:{m:02d}:{s:02d}.{ms:03d}+00:00"

log = logging.getLogger("station.db")


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON}


class Job(Base):
    __tablename__ = "jobs"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    sku: Mapped[str] = mapped_column(String(128), index=True)
    name: Mapped[str] = mapped_column(String(256), default="")
    source: Mapped[str] = mapped_column(String(16), default="rig")       # rig | upload
    state: Mapped[str] = mapped_column(String(16), index=True, default="queued")
    next_stage: Mapped[str | None] = mapped_column(String(32), nullable=True)
    stage: Mapped[str | None] = mapped_column(String(32), nullable=True)  # running or last run
    folder: Mapped[str] = mapped_column(Text, default="")
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    failed_stage: Mapped[str | None] = mapped_column(String(32), nullable=True)
    failed_device: Mapped[str | None] = mapped_column(String(128), nullable=True)
    timings: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    archetype: Mapped[str | None] = mapped_column(String(16), nullable=True)
    confidence: Mapped[float | None] = mapped_column(Float, nullable=True)
    review: Mapped[str | None] = mapped_column(String(16), nullable=True)   # approved | rejected
    review_note: Mapped[str | None] = mapped_column(Text, nullable=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    worker: Mapped[str | None] = mapped_column(String(64), nullable=True)   # the lease: owner's name,
    heartbeat_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    owner_pid: Mapped[int | None] = mapped_column(Integer, nullable=True)       # its process,
    owner_host: Mapped[str | None] = mapped_column(String(255), nullable=True)  # host
    owner_boot: Mapped[str | None] = mapped_column(String(64), nullable=True)   # and boot id
    generation: Mapped[int] = mapped_column(Integer, default=0, server_default="0")  # fencing token
    crashes: Mapped[int] = mapped_column(Integer, default=0, server_default="0")  # since it last finished
    created_at: Mapped[float] = mapped_column(Float, default=now)
    updated_at: Mapped[float] = mapped_column(Float, default=now, index=True)
    started_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    finished_at: Mapped[float | None] = mapped_column(Float, nullable=True)

    def public(self) -> dict[str, Any]:
        return public_job({c: getattr(self, c) for c in JOB_COLUMNS})


JOB_COLUMNS = tuple(c.name for c in Job.__table__.columns)
_PUBLIC_KEYS = ("id", "sku", "name", "source", "state", "stage", "next_stage", "error", "failed_stage",
                "failed_device", "archetype", "confidence", "review", "review_note", "attempts")


def public_job(row: Any, timings: bool = True) -> dict[str, Any]:
    """The API's view of a job row (a `Job` or a mapping of its columns)."""
    out = {k: row[k] for k in _PUBLIC_KEYS}
    if timings:
        out["timings_s"] = row["timings"] or {}
    for k in ("created_at", "updated_at", "started_at", "finished_at"):
        out[k] = iso(row[k])
    out["updated_ts"] = row["updated_at"]
    return out


class Flag(Base):
    __tablename__ = "flags"

    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    updated_at: Mapped[float] = mapped_column(Float, default=now)


class Device(Base):
    __tablename__ = "devices"

    name: Mapped[str] = mapped_column(String(128), primary_key=True)
    kind: Mapped[str] = mapped_column(String(32), default="")
    ok: Mapped[int] = mapped_column(Integer, default=0)
    identity: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    state: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    checked_at: Mapped[float] = mapped_column(Float, default=now)

    def public(self) -> dict[str, Any]:
        return {"name": self.name, "kind": self.kind, "ok": bool(self.ok), "identity": self.identity,
                "state": self.state, "error": self.error, "checked_at": iso(self.checked_at)}


class Sku(Base):
    __tablename__ = "skus"

    sku: Mapped[str] = mapped_column(String(128), primary_key=True)
    name: Mapped[str] = mapped_column(String(256), default="")
    imported_at: Mapped[float] = mapped_column(Float, default=now)


def make_engine(url: str) -> Engine:
    """An engine on ``url``; SQLite gets WAL mode, a busy timeout and foreign keys."""
    sqlite = url.startswith("sqlite")
    engine = create_engine(url, connect_args={"timeout": 30, "check_same_thread": False} if sqlite else {},
                           pool_pre_ping=not sqlite)
    if sqlite:
        @event.listens_for(engine, "connect")
        def _pragmas(conn, _record):  # noqa: ANN001
            cur = conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.close()
    for attempt in range(3):
        try:
            Base.metadata.create_all(engine)
            break
        except DBAPIError:        # another process created a table meanwhile: look again
            if attempt == 2:
                raise
    upgrade_schema(engine)
    return engine


def upgrade_schema(engine: Engine) -> list[str]:
    """Add to the tables of an older database the columns this version has and it lacks
    (``ALTER TABLE ... ADD COLUMN``, with the column's server default); returns those added as
    ``table.column``. Columns are only ever added here: nothing is renamed, changed or dropped.
    Safe when several processes open the database at once."""
    added = []
    q = engine.dialect.identifier_preparer.quote
    for table in Base.metadata.sorted_tables:
        insp = inspect(engine)
        if not insp.has_table(table.name):
            continue
        have = {c["name"] for c in insp.get_columns(table.name)}
        for col in table.columns:
            if col.name in have:
                continue
            ddl = f"ALTER TABLE {q(table.name)} ADD COLUMN {q(col.name)} {col.type.compile(dialect=engine.dialect)}"
            if col.server_default is not None:
                ddl += f" DEFAULT {col.server_default.arg}" + ("" if col.nullable else " NOT NULL")
            try:
                with engine.begin() as conn:
                    conn.execute(text(ddl))
            except DBAPIError:
                if col.name not in {c["name"] for c in inspect(engine).get_columns(table.name)}:
                    raise
                continue      # another process added it meanwhile
            added.append(f"{table.name}.{col.name}")
    if added:
        log.info("database upgraded: added %s", ", ".join(added))
    return added
