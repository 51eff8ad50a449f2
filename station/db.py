"""The job queue and station state in a SQL database (SQLAlchemy; SQLite by default).

Tables: ``jobs`` (one row per product capture and its processing), ``flags`` (station-wide
switches such as the e-stop), ``devices`` (the last health report of every rig device) and
``skus`` (the imported work list). Every process (the service, the capture worker, the
processing workers) opens its own engine on the same URL; SQLite runs in WAL mode so that
readers never wait for the writer.

Job states: ``queued`` -> ``capturing`` -> ``reconstructing`` -> ``classifying`` ->
``measuring`` -> ``modeling`` -> ``done`` | ``needs_review``; any of them -> ``failed``.
A job's ``next_stage`` names the first stage not finished yet; a worker claims a queued job,
runs its stages from there and heartbeats; a job whose worker stops heartbeating is taken
over by another worker.
"""
from __future__ import annotations

import functools
import json
import time
from typing import Any

from sqlalchemy import JSON, Float, Integer, String, Text, create_engine, event, func, literal, select, type_coerce, update
from sqlalchemy.engine import Engine
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker

STATES = ("queued", "capturing", "reconstructing", "classifying", "measuring", "modeling",
          "done", "needs_review", "failed")
ACTIVE_STATES = ("capturing", "reconstructing", "classifying", "measuring", "modeling")
FINAL_STATES = ("done", "needs_review", "failed")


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
    worker: Mapped[str | None] = mapped_column(String(64), nullable=True)
    heartbeat_at: Mapped[float | None] = mapped_column(Float, nullable=True)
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
    Base.metadata.create_all(engine)
    return engine


class Store:
    """Every read and write of the queue; safe to share between threads."""

    def __init__(self, url: str):
        self.url = url
        self.engine = make_engine(url)
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)

    def session(self) -> Session:
        return self.sessions()

    def close(self) -> None:
        self.engine.dispose()

    # ------------------------------------------------------------------ jobs
    def create_job(self, sku: str, name: str, source: str, next_stage: str, folder_root: str) -> Job:
        with self.session() as s, s.begin():
            job = Job(sku=sku, name=name, source=source, state="queued", next_stage=next_stage, folder="")
            s.add(job)
            s.flush()
            job.folder = f"{folder_root}/{job.id:06d}"
        return job

    def get(self, job_id: int) -> Job | None:
        with self.session() as s:
            return s.get(Job, job_id)

    def list_jobs(self, state: str | None = None, sku: str | None = None, limit: int = 100, offset: int = 0,
                  since: float | None = None, newest_first: bool = True) -> tuple[list[Job], int]:
        with self.session() as s:
            q = select(Job)
            c = select(func.count(Job.id))
            if state:
                states = state.split(",")
                q, c = q.where(Job.state.in_(states)), c.where(Job.state.in_(states))
            if sku:
                q, c = q.where(Job.sku.like(f"%{sku}%")), c.where(Job.sku.like(f"%{sku}%"))
            if since is not None:
                q, c = q.where(Job.updated_at > since), c.where(Job.updated_at > since)
            q = q.order_by(Job.id.desc() if newest_first else Job.id.asc()).limit(limit).offset(offset)
            return list(s.scalars(q)), int(s.scalar(c) or 0)

    def list_json(self, state: str | None = None, sku: str | None = None, limit: int = 100, offset: int = 0,
                  newest_first: bool = True) -> tuple[list[str], int]:
        """`list_jobs` as the API's JSON objects, one string per job, read without ORM objects
        and without decoding the stored timings (the hot path of the dashboard's list)."""
        t = Job.__table__
        cols = [c for c in t.c if c.name != "timings"] + [type_coerce(t.c.timings, Text).label("timings_raw")]
        q = select(*cols)
        c = select(func.count(t.c.id))
        if state:
            states = state.split(",")
            q, c = q.where(t.c.state.in_(states)), c.where(t.c.state.in_(states))
        if sku:
            q, c = q.where(t.c.sku.like(f"%{sku}%")), c.where(t.c.sku.like(f"%{sku}%"))
        q = q.order_by(t.c.id.desc() if newest_first else t.c.id.asc()).limit(limit).offset(offset)
        if self.engine.dialect.name == "sqlite":
            # SQLite builds each job's JSON object itself (json_object, in C): the list of a
            # thousand jobs is then a join of strings
            fields = []
            for k in _PUBLIC_KEYS:
                fields += [literal(k), t.c[k]]
            for k in ("created_at", "updated_at", "started_at", "finished_at"):
                fields += [literal(k), func.strftime("%Y-%m-%dT%H:%M:%f+00:00", t.c[k], "unixepoch")]
            fields += [literal("updated_ts"), t.c.updated_at, literal("timings_s"),
                       func.json(func.coalesce(type_coerce(t.c.timings, Text), "{}"))]
            jq = q.with_only_columns(func.json_object(*fields))
            with self.engine.connect() as conn:
                out = list(conn.execute(jq).scalars())
                total = int(conn.execute(c).scalar() or 0)
            return out, total
        dumps = json.JSONEncoder(separators=(",", ":")).encode
        out = []
        with self.engine.connect() as conn:
            for r in conn.execute(q).mappings():
                d = public_job(r, timings=False)
                out.append(f'{dumps(d)[:-1]},"timings_s":{r["timings_raw"] or "{}"}}}')
            total = int(conn.execute(c).scalar() or 0)
        return out, total

    def counts(self) -> dict[str, int]:
        with self.session() as s:
            rows = s.execute(select(Job.state, func.count(Job.id)).group_by(Job.state)).all()
        return {st: 0 for st in STATES} | {k: int(v) for k, v in rows}

    def update(self, job_id: int, **values: Any) -> None:
        values["updated_at"] = now()
        with self.session() as s, s.begin():
            s.execute(update(Job).where(Job.id == job_id).values(**values))

    def claim(self, worker: str, capture: bool, lease_s: float) -> Job | None:
        """Take the oldest job that is queued (``capture``: waiting for the rig; else waiting for
        processing) or whose worker stopped heartbeating ``lease_s`` ago. Atomic across processes."""
        for _ in range(5):
            with self.session() as s:
                stale = now() - lease_s
                cond = (Job.next_stage == "capture") if capture else (Job.next_stage != "capture")
                q = (select(Job.id, Job.state, Job.heartbeat_at)
                     .where(cond, Job.next_stage.is_not(None))
                     .where((Job.state == "queued") | (Job.state.in_(ACTIVE_STATES) & (Job.heartbeat_at < stale)))
                     .order_by(Job.id.asc()).limit(1))
                row = s.execute(q).first()
            if row is None:
                return None
            jid, st, hb = row
            with self.session() as s, s.begin():
                cur = s.execute(update(Job).where(Job.id == jid, Job.state == st,
                                                  (Job.heartbeat_at == hb) if hb is not None else Job.heartbeat_at.is_(None))
                                .values(worker=worker, heartbeat_at=now(), updated_at=now(),
                                        started_at=func.coalesce(Job.started_at, now())))
                if cur.rowcount == 1:
                    return s.get(Job, jid)
        return None

    def heartbeat(self, worker: str, job_id: int) -> None:
        with self.session() as s, s.begin():
            s.execute(update(Job).where(Job.id == job_id, Job.worker == worker).values(heartbeat_at=now()))

    def requeue_orphans(self) -> int:
        """Put every running job back in the queue (the service starts and owns every worker)."""
        with self.session() as s, s.begin():
            cur = s.execute(update(Job).where(Job.state.in_(ACTIVE_STATES))
                            .values(state="queued", worker=None, heartbeat_at=None, updated_at=now()))
            return cur.rowcount

    def position(self, job_id: int) -> int:
        with self.session() as s:
            return int(s.scalar(select(func.count(Job.id)).where(Job.state == "queued", Job.id < job_id)) or 0)

    # ------------------------------------------------------------------ flags, devices, skus
    def flag(self, key: str) -> dict[str, Any] | None:
        with self.session() as s:
            f = s.get(Flag, key)
            return dict(f.value) if f is not None else None

    def set_flag(self, key: str, value: dict[str, Any] | None) -> None:
        with self.session() as s, s.begin():
            f = s.get(Flag, key)
            if value is None:
                if f is not None:
                    s.delete(f)
            elif f is None:
                s.add(Flag(key=key, value=value, updated_at=now()))
            else:
                f.value, f.updated_at = value, now()

    def set_devices(self, reports: list[dict[str, Any]]) -> None:
        with self.session() as s, s.begin():
            for r in reports:
                d = s.get(Device, r["name"]) or Device(name=r["name"])
                d.kind, d.ok, d.identity = r.get("kind", ""), int(bool(r.get("ok"))), r.get("identity") or {}
                d.state, d.error, d.checked_at = r.get("state") or {}, r.get("error"), now()
                s.add(d)

    def devices(self) -> list[Device]:
        with self.session() as s:
            return list(s.scalars(select(Device).order_by(Device.name)))

    def import_skus(self, rows: list[tuple[str, str]]) -> int:
        with self.session() as s, s.begin():
            for sku, name in rows:
                row = s.get(Sku, sku)
                if row is None:
                    s.add(Sku(sku=sku, name=name))
                elif name:
                    row.name = name
        return len(rows)

    def worklist(self, limit: int = 200) -> list[dict[str, Any]]:
        """Imported SKUs that have no job yet, oldest import first."""
        with self.session() as s:
            done = select(Job.sku)
            rows = s.scalars(select(Sku).where(Sku.sku.not_in(done)).order_by(Sku.imported_at, Sku.sku).limit(limit))
            return [{"sku": r.sku, "name": r.name} for r in rows]

    def sku_name(self, sku: str) -> str | None:
        with self.session() as s:
            r = s.get(Sku, sku)
            return r.name if r is not None else None

