"""One job, one owner: the lease, its fencing token (``generation``), crashes, the schema upgrade."""
from __future__ import annotations

import json
import logging
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

from tests.station.conftest import make_settings

SLOW = "tests.station.fakestages:SLOW"
ROOT = Path(__file__).resolve().parents[2]


def _wait(cond, timeout: float = 20.0, what: str = "") -> None:
    t_end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"still waiting after {timeout} s: {what}")
        time.sleep(0.02)


def _settings(tmp_path, product_mesh, **kw):
    s = make_settings(tmp_path, product_mesh, stages=SLOW, lease_s=30.0, **kw)
    Path(s.data_dir).mkdir(parents=True, exist_ok=True)
    return s


def _runs(settings) -> list[str]:
    p = Path(settings.data_dir) / "measure-runs.log"
    return p.read_text().splitlines() if p.is_file() else []


def _captured_job(store, settings, sku: str = "SKU-1") -> tuple[int, Path]:
    """A job whose capture is done, waiting for processing at 'measure'."""
    from pipeline.stage import open_stage, write_json

    job = store.create_job(sku, "", "rig", "capture", str(Path(settings.jobs_dir).resolve()))
    folder = Path(job.folder)
    folder.mkdir(parents=True)
    write_json(folder / "job.json", {"id": job.id, "sku": sku, "name": "", "source": "rig"})
    with open_stage(folder, "capture", {}, None) as st:
        st.results["views"] = 0
    store.update(job.id, next_stage="measure")
    return job.id, folder


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_stale_workers_commit_is_refused_and_the_result_is_one(tmp_path, product_mesh, caplog):
    """Two workers on one job: the first stops reporting (its lease is made to expire), the
    second takes the job over; the first finishes its stage after that and nothing of it
    reaches the job: neither its outputs nor a change of the job's row, nor a heartbeat."""
    from station.db import Store
    from station.worker import Worker

    caplog.set_level(logging.WARNING, logger="station")
    settings = _settings(tmp_path, product_mesh)
    store = Store(settings.db_url)
    try:
        jid, folder = _captured_job(store, settings)
        data = Path(settings.data_dir)
        (data / "hold-measure-A").touch()
        (data / "hold-measure-B").touch()
        a = Worker(settings, store, "process", name="A")
        b = Worker(settings, store, "process", name="B")
        ta = threading.Thread(target=a.run_once, name="A")
        ta.start()
        _wait(lambda: any(r.startswith("start") and r.endswith(":A") for r in _runs(settings)), what="A measuring")
        job = store.get(jid)
        assert (job.state, job.worker, job.generation, job.owner_pid) == ("measuring", "A", 1, os.getpid())

        store.update(jid, heartbeat_at=time.time() - 60)     # A stops reporting: its lease expires
        tb = threading.Thread(target=b.run_once, name="B")
        tb.start()
        _wait(lambda: any(r.startswith("start") and r.endswith(":B") for r in _runs(settings)), what="B measuring")
        job = store.get(jid)
        assert (job.worker, job.generation, job.crashes, job.attempts) == ("B", 2, 1, 1)   # a take-over is a crash
        assert len(list(folder.glob(".measure.tmp-g1-*"))) == 1 and len(list(folder.glob(".measure.tmp-g2-*"))) == 1

        # the stale worker's heartbeat does not extend the new owner's lease, nor may it write
        assert store.heartbeat(jid, 1) is False and store.get(jid).heartbeat_at == job.heartbeat_at
        assert store.commit(jid, 1, state="failed", error="stale") is False

        (data / "hold-measure-A").unlink()                  # A finishes its stage now
        ta.join(timeout=20)
        assert not ta.is_alive()
        assert any(r.startswith("end") and r.endswith(":A") for r in _runs(settings))   # its folder stayed its own
        assert not (folder / "measure").exists()             # its result was dropped
        assert not list(folder.glob(".measure.tmp-g1-*"))
        job = store.get(jid)
        assert (job.state, job.worker, job.generation, job.error) == ("measuring", "B", 2, None)
        assert "is no longer this worker's" in caplog.text and "stops working on the job" in caplog.text

        (data / "hold-measure-B").unlink()
        tb.join(timeout=20)
        assert not tb.is_alive()
        job = store.get(jid)
        assert job.state == "done" and job.error is None and job.worker is None
        doc = json.loads((folder / "measure" / "stage.json").read_text())
        assert doc["results"]["by"].endswith(":B")
        assert json.loads((folder / "measure" / "parameters.json").read_text())["by"].endswith(":B")
        assert doc["inputs"]["capture"] == str(folder / "capture")     # the job's path, not the run's
        assert sorted(p.name for p in folder.iterdir()) == ["capture", "job.json", "measure", "model", "report.json"]
    finally:
        store.close()


def test_crashes_count_up_to_max_crashes_then_the_job_fails(tmp_path, product_mesh):
    """A take-over after a lease expiry or of a dead owner counts as a crash, and so does a
    re-queue by `station serve`; a live owner keeps its job; at ``max_crashes`` the job fails
    with that reason instead of running again, and a retry starts the count again."""
    from station.db import Owner, Store, boot_id
    from station.jobs import retry
    from station.stages import load_stages
    from station.worker import Worker

    settings = _settings(tmp_path, product_mesh, max_crashes=3)
    store = Store(settings.db_url)
    host, boot = socket.gethostname(), boot_id()
    try:
        jid, folder = _captured_job(store, settings)

        def runs_measure(owner: Owner):
            job = store.claim(owner, capture=False, lease_s=settings.lease_s)
            assert job is not None and job.worker == owner.name
            assert store.commit(jid, job.generation, state="measuring", stage="measure")
            return job

        job = runs_measure(Owner("ghost", _dead_pid(), host, boot))        # then its process dies
        assert (job.generation, job.crashes, job.attempts) == (1, 0, 0)
        job = runs_measure(Owner("me", os.getpid(), host, boot))           # at once: its owner is known dead
        assert (job.generation, job.crashes, job.attempts) == (2, 1, 1)
        assert store.claim(Owner("other", os.getpid(), host, boot), capture=False, lease_s=30.0) is None  # alive
        store.update(jid, heartbeat_at=time.time() - 60)                   # "me" stopped reporting
        job = runs_measure(Owner("far", _dead_pid(), "another-host", "another-boot"))
        assert (job.generation, job.crashes) == (3, 2)
        # an owner on another machine is never known dead: its lease has to expire first
        assert store.claim(Owner("w", os.getpid(), host, boot), capture=False, lease_s=30.0) is None
        assert store.requeue_orphans(lease_s=30.0) == 0
        store.update(jid, heartbeat_at=time.time() - 60)
        assert store.requeue_orphans(lease_s=30.0) == 1                     # the service starting
        job = store.get(jid)
        assert (job.state, job.worker, job.generation, job.crashes, job.attempts) == ("queued", None, 4, 3, 3)

        w = Worker(settings, store, "process")
        assert w.run_once()
        job = store.get(jid)
        assert job.state == "failed" and job.failed_stage == "measure" and job.next_stage == "measure"
        assert job.error.startswith("the worker crashed 3 times on this job (last in stage measure); ")
        assert job.attempts == 3 and job.worker is None
        assert not _runs(settings)                                         # it did not run again
        report = json.loads((folder / "report.json").read_text())
        assert report["error"]["type"] == "WorkerCrashed" and report["failed_stage"] == "measure"

        retry(store, load_stages(settings.stages), jid)                    # the operator retries it
        assert w.run_once()
        job = store.get(jid)
        assert job.state == "done" and job.crashes == 0 and job.attempts == 4
    finally:
        store.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _running(pid: int) -> bool:
    from station.db import pid_running

    return pid_running(pid)


def test_killed_service_workers_stop_and_one_owner_commits(tmp_path, product_mesh):
    """`station serve` SIGKILLed while its worker measures, then started again at once (what
    systemd does): the old worker hands the job back and exits instead of measuring on; the
    new one runs the stage and commits it, once; the job is never failed meanwhile."""
    from station.db import Store

    data = tmp_path / "data"
    cfg = tmp_path / "station.toml"
    cfg.write_text(f"""
data_dir = "{data}"
stages = "{SLOW}"
port = {_free_port()}
poll_s = 0.05
lease_s = 30.0
health_s = 60.0
workers = 1
[sim]
preset = "ci"
width = 160
height = 120
product = "{product_mesh}"
truth = false
[pipeline.measure]
sleep_s = 3.0
""")
    settings = _settings(tmp_path, product_mesh)
    store = Store(settings.db_url)
    env = {k: v for k, v in os.environ.items() if not k.startswith("STATION_")}
    env["PYTHONPATH"] = str(ROOT)

    def serve(n: int) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-m", "station", "serve", "--config", str(cfg)], env=env,
                                cwd=tmp_path, stdout=open(tmp_path / f"serve-{n}.log", "w"), stderr=subprocess.STDOUT)

    jid, folder = _captured_job(store, settings)
    first = serve(1)
    second = None
    try:
        _wait(lambda: _runs(settings), timeout=60, what="the first service's worker measuring")
        old_pid = int(_runs(settings)[0].split()[1].split(":")[0])
        assert store.get(jid).owner_pid == old_pid
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=10)
        t_kill = time.monotonic()
        second = serve(2)
        seen, orphan_gone = set(), None

        def finished() -> bool:
            nonlocal orphan_gone
            if orphan_gone is None and not _running(old_pid):
                orphan_gone = time.monotonic() - t_kill
            state = store.get(jid).state
            seen.add(state)
            return state in ("done", "needs_review") and orphan_gone is not None

        _wait(finished, timeout=60, what="the job to finish and the orphaned worker to stop")
        assert orphan_gone < 2.5, f"the orphaned worker {old_pid} went on for {orphan_gone:.1f} s"
        job = store.get(jid)
        assert job.state == "done" and job.error is None and "failed" not in seen
        runs = _runs(settings)
        assert f"end {old_pid}:" not in "\n".join(runs)                       # the orphan did not measure on
        new_pid = int(json.loads((folder / "measure" / "stage.json").read_text())["results"]["by"].split(":")[0])
        assert new_pid != old_pid and [r.split()[0] for r in runs] == ["start", "start", "end"]
        assert job.attempts == 0 and job.crashes == 0                          # handed back: not a crash
        assert not [p.name for p in folder.iterdir() if p.name.startswith(".")]
    finally:
        for p in (first, second):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
        store.close()


OLD_SCHEMA = """
CREATE TABLE jobs (
    id INTEGER NOT NULL, sku VARCHAR(128) NOT NULL, name VARCHAR(256) NOT NULL, source VARCHAR(16) NOT NULL,
    state VARCHAR(16) NOT NULL, next_stage VARCHAR(32), stage VARCHAR(32), folder TEXT NOT NULL, error TEXT,
    failed_stage VARCHAR(32), failed_device VARCHAR(128), timings JSON NOT NULL, archetype VARCHAR(16),
    confidence FLOAT, review VARCHAR(16), review_note TEXT, attempts INTEGER NOT NULL, worker VARCHAR(64),
    heartbeat_at FLOAT, created_at FLOAT NOT NULL, updated_at FLOAT NOT NULL, started_at FLOAT, finished_at FLOAT,
    PRIMARY KEY (id)
);
CREATE INDEX ix_jobs_state ON jobs (state);
CREATE INDEX ix_jobs_sku ON jobs (sku);
CREATE INDEX ix_jobs_updated_at ON jobs (updated_at);
"""


def _old_database(path: Path) -> None:
    """The jobs table as the version before the lease created it, with a job running and one queued."""
    con = sqlite3.connect(path)
    con.executescript(OLD_SCHEMA)
    t = time.time()
    con.execute("INSERT INTO jobs (sku, name, source, state, next_stage, stage, folder, timings, attempts, worker, "
                "heartbeat_at, created_at, updated_at) VALUES ('SKU-OLD', '', 'rig', 'measuring', 'measure', "
                "'measure', '/x/000001', '{}', 0, 'host:123:process:1', ?, ?, ?)", (t - 600, t - 900, t - 600))
    con.execute("INSERT INTO jobs (sku, name, source, state, next_stage, folder, timings, attempts, created_at, "
                "updated_at) VALUES ('SKU-Q', '', 'rig', 'queued', 'measure', '/x/000002', '{}', 0, ?, ?)", (t, t))
    con.commit()
    con.close()


def test_a_database_of_the_previous_version_is_upgraded(tmp_path):
    from sqlalchemy import inspect

    from station.db import Store, upgrade_schema

    db = tmp_path / "station.db"
    _old_database(db)
    store = Store(f"sqlite:///{db}")
    try:
        cols = {c["name"] for c in inspect(store.engine).get_columns("jobs")}
        assert {"generation", "crashes", "owner_pid", "owner_host", "owner_boot"} <= cols
        old = store.get(1)
        assert (old.sku, old.state, old.worker, old.generation, old.crashes) == ("SKU-OLD", "measuring",
                                                                                "host:123:process:1", 0, 0)
        assert upgrade_schema(store.engine) == []                # nothing more to add
        assert store.requeue_orphans(lease_s=15.0) == 1          # its heartbeat is 10 minutes old
        job = store.claim("w", capture=False, lease_s=15.0)
        assert job.id == 1 and job.generation == 2 and job.crashes == 1
        assert store.claim("w", capture=False, lease_s=15.0).id == 2
        rows, total = store.list_json()
        assert total == 2 and json.loads(rows[0])["sku"] == "SKU-Q"
    finally:
        store.close()

    # several processes opening an old database at once: each adds what is missing or finds it added
    db2 = tmp_path / "two.db"
    _old_database(db2)
    errors, stores = [], []
    go = threading.Barrier(3)

    def open_it():
        go.wait()
        try:
            stores.append(Store(f"sqlite:///{db2}"))
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=open_it) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert not errors and len(stores) == 3
    assert stores[0].get(2).generation == 0
    for s in stores:
        s.close()
