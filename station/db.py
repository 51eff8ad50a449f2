"""The job queue and station state in a SQL database (SQLAlchemy; SQLite by default).

Tables: ``jobs`` (one row per product capture and its processing), ``flags`` (station-wide
switches such as the e-stop), ``devices`` (the last health report of every rig device) and
``skus`` (the imported work list). Every process (the service, the capture worker, the
processing workers) opens its own engine on the same URL; SQLite runs in WAL mode so that
readers never wait for the writer.

Job states: ``queued`` -> ``capturing`` -> ``reconstructing`` -> ``classifying`` ->
``measuring`` -> ``modeling`` -> ``done`` | ``needs_review``; any of them -> ``failed``; an
operator's review: ``done`` | ``needs_review`` -> ``done`` (approved) | ``rejected``.
A job's ``next_stage`` names the first stage not finished yet; a worker claims a queued job,
runs its stages from there and heartbeats; a job whose worker stops heartbeating (or is a
process of this machine that died) is taken over by another worker. The claim is a lease:
owner (``worker``, ``owner_pid``, ``owner_host``, ``owner_boot``), ``heartbeat_at`` and
``generation``, the fencing token every write of the owner is checked against (`Store.commit`,
`Store.heartbeat`); ``crashes`` counts the take-overs since the job last finished.
An older database gets the columns it lacks when it is opened (`upgrade_schema`).

The tables, the job states and the engine are `station.tables`', the lease holder `Owner` and
`owner_gone` are `station.lease`'; this module holds the queue's reads and writes (`Store`)
and re-exports them all.
"""
from __future__ import annotations

import json
import logging
import socket
from typing import Any

from sqlalchemy import Text, func, literal, select, type_coerce, update
from sqlalchemy.orm import Session, sessionmaker

from station.lease import LeaseLost, Owner, boot_id, owner_gone, pid_running
from station.tables import (_PUBLIC_KEYS, ACTIVE_STATES, FINAL_STATES, JOB_COLUMNS, STATES, Base, Device, Flag, Job,
                            Sku, iso, make_engine, now, public_job, upgrade_schema)

__all__ = ["ACTIVE_STATES", "FINAL_STATES", "JOB_COLUMNS", "STATES", "Base", "Device", "Flag", "Job", "LeaseLost",
           "Owner", "Sku", "Store", "boot_id", "iso", "make_engine", "now", "owner_gone", "pid_running", "public_job",
           "upgrade_schema"]

log = logging.getLogger("station.db")


#: The columns of a job nobody holds.
_NO_OWNER: dict[str, Any] = dict(worker=None, heartbeat_at=None, owner_pid=None, owner_host=None, owner_boot=None)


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

    def commit(self, job_id: int, fence: int, **values: Any) -> bool:
        """`update` by the job's owner: written only while ``fence`` is still the job's
        generation, in one ``UPDATE ... WHERE id = ? AND generation = ?``. False: the job has
        been taken over (or handed back) and nothing was written."""
        values["updated_at"] = now()
        with self.session() as s, s.begin():
            cur = s.execute(update(Job).where(Job.id == job_id, Job.generation == fence).values(**values))
            return cur.rowcount == 1

    def release(self, job_id: int, fence: int, **values: Any) -> bool:
        """The owner lets the job go (``values``: its new state, next stage...): the lease is
        cleared and the generation moves on, so that nothing of this owner's is written any
        more. False: it was no longer the owner."""
        return self.commit(job_id, fence, **{**values, **_NO_OWNER, "generation": Job.generation + 1})

    def heartbeat(self, job_id: int, fence: int) -> bool:
        """The owner's heartbeat: extends the lease only while ``fence`` is still the job's
        generation (a worker that lost the job never extends its new owner's lease)."""
        with self.session() as s, s.begin():
            cur = s.execute(update(Job).where(Job.id == job_id, Job.generation == fence).values(heartbeat_at=now()))
            return cur.rowcount == 1

    def claim(self, worker: str | Owner, capture: bool, lease_s: float) -> Job | None:
        """Take the oldest job this worker may run, atomically across processes, and return it
        with its lease: ``generation`` one more than before (the fencing token of every write
        of the new owner: `commit`, `heartbeat`), the owner (name, pid, host, boot id) and the
        heartbeat set. ``capture``: jobs waiting for the rig; else those waiting for processing.

        A job is free when it is queued and nobody holds it. A job held by a worker (running,
        or claimed and not started) is taken over when that worker is gone: its heartbeat is
        ``lease_s`` old, or it is a process of this machine that no longer runs. A take-over
        is a crash of the job's worker: ``crashes`` and ``attempts`` count it (the worker fails
        a job whose crashes reach ``max_crashes``)."""
        owner = worker if isinstance(worker, Owner) else Owner.here(worker)
        host, boot = socket.gethostname(), boot_id()
        for _ in range(5):
            stale = now() - lease_s
            cond = (Job.next_stage == "capture") if capture else (Job.next_stage != "capture")
            free = (Job.state == "queued") & Job.worker.is_(None)
            held = Job.state.in_(ACTIVE_STATES) | ((Job.state == "queued") & Job.worker.is_not(None))
            maybe_gone = (Job.heartbeat_at.is_(None) | (Job.heartbeat_at < stale)
                          | ((Job.owner_host == host) & (Job.owner_boot == boot)))
            q = (select(Job.id, Job.generation, Job.state, Job.worker, Job.heartbeat_at, Job.owner_pid,
                        Job.owner_host, Job.owner_boot)
                 .where(cond, Job.next_stage.is_not(None)).where(free | (held & maybe_gone))
                 .order_by(Job.id.asc()).limit(64))
            with self.session() as s:
                rows = s.execute(q).all()
            pick = None
            for r in rows:
                if r.state == "queued" and r.worker is None:
                    pick = (r, None)
                elif r.heartbeat_at is None or r.heartbeat_at < stale:
                    pick = (r, f"its lease expired ({lease_s:g} s without a heartbeat)")
                elif owner_gone(r.owner_pid, r.owner_host, r.owner_boot):
                    pick = (r, f"its process {r.owner_pid} is gone")
                if pick is not None:
                    break
            if pick is None:
                return None
            r, why = pick
            t = now()
            where = [Job.id == r.id, Job.generation == r.generation, Job.state == r.state]
            where.append(Job.heartbeat_at == r.heartbeat_at if r.heartbeat_at is not None
                         else Job.heartbeat_at.is_(None))
            where.append(Job.worker == r.worker if r.worker is not None else Job.worker.is_(None))
            values: dict[str, Any] = dict(generation=Job.generation + 1, worker=owner.name, owner_pid=owner.pid,
                                          owner_host=owner.host, owner_boot=owner.boot, heartbeat_at=t,
                                          updated_at=t, started_at=func.coalesce(Job.started_at, t))
            if why is not None:
                values.update(crashes=Job.crashes + 1, attempts=Job.attempts + 1)
            with self.session() as s, s.begin():
                cur = s.execute(update(Job).where(*where).values(**values))
                if cur.rowcount == 1:
                    job = s.get(Job, r.id)
            if cur.rowcount == 1:
                if why is not None:
                    log.warning("job %s: %s takes it over from %s, %s (crash %d of the job)", r.id, owner.name,
                                r.worker, why, job.crashes)
                return job
        return None

    def requeue_orphans(self, lease_s: float | None = None) -> int:
        """Put back in the queue the running jobs whose worker is gone (`station serve` on
        start): the lease expired (no heartbeat for ``lease_s``) or the owner is a process of
        this machine that no longer runs. A job still held by a live worker stays its own;
        one of a worker elsewhere that does not report any more is re-queued once its lease
        has expired. ``lease_s`` None: every running job (the caller knows that no worker
        runs). Each counts as a crash of its job. Returns how many were re-queued."""
        held = Job.state.in_(ACTIVE_STATES) | ((Job.state == "queued") & Job.worker.is_not(None))
        with self.session() as s:
            rows = s.execute(select(Job.id, Job.generation, Job.heartbeat_at, Job.owner_pid, Job.owner_host,
                                    Job.owner_boot, Job.worker).where(held)).all()
        n = 0
        stale = None if lease_s is None else now() - lease_s
        for r in rows:
            expired = stale is None or r.heartbeat_at is None or r.heartbeat_at < stale
            if not expired and not owner_gone(r.owner_pid, r.owner_host, r.owner_boot):
                log.info("job %s is still held by %s (process %s on %s): it stays its own", r.id, r.worker,
                         r.owner_pid, r.owner_host)
                continue
            hb = Job.heartbeat_at == r.heartbeat_at if r.heartbeat_at is not None else Job.heartbeat_at.is_(None)
            with self.session() as s, s.begin():
                cur = s.execute(update(Job).where(Job.id == r.id, Job.generation == r.generation, hb)
                                .values(state="queued", generation=Job.generation + 1, crashes=Job.crashes + 1,
                                        attempts=Job.attempts + 1, updated_at=now(), **_NO_OWNER))
                n += cur.rowcount
        return n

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

