"""Workers: take jobs from the queue and run their stages in order, one job at a time.

Roles:
- ``capture``: the one process that owns the rig. Takes jobs waiting for their capture, in
  order, captures them and hands them on to processing; stops the rig when the e-stop is
  engaged (the capture in progress is aborted, the trigger box and the turntable get ABORT,
  the lights go off; the trigger box's hardware e-stop input engages it too), refuses to
  capture until it is cleared, and reports device health.
- ``process``: runs the pipeline stages of captured jobs (``settings.workers`` of them).
- ``all``: both in one loop (a single-process station, and the tests).

One job, one owner: a worker holds the job it runs through a lease (`station.db.Store.claim`):
its name and process (pid, host, boot id), a heartbeat every ``settings.lease_s / 3`` and the
job's ``generation``, a fencing token one higher at every claim, take-over and release. Every
write of the owner is fenced by it: each change of the job's row is one ``UPDATE ... WHERE
id = ? AND generation = ?``, the heartbeat too, and a stage's outputs reach the job folder only
after that check. Each run of a stage works in a private folder of its own
(`station.stages.open_run`: ``.<stage>.tmp-g<generation>-<random>/``, the job's other
entries linked in), and its outputs are moved into the job folder when it finishes
(`station.stages.commit_run`, after the fenced check, which also renews the lease), so two
runs never share a file. A worker that finds the job is
no longer its own (`station.db.LeaseLost`: its heartbeat or a fenced write refused) drops what
it was doing, logs why and stops working on the job.

A job resumes at its first unfinished stage (`station.stages.first_unfinished`), so a worker
that dies mid-job loses at most the stage it was running: another worker takes the job over
when its heartbeat is ``settings.lease_s`` old, or at once when its owner is a process of this
machine that no longer runs. A take-over counts as a crash (``crashes``, and ``attempts``): the
job whose workers crashed ``settings.max_crashes`` times fails with that reason instead of
being run again. ``station serve`` starts its workers with ``parent_pid``: a worker whose
service process is gone hands its job back and exits (`run_workers`); on start the service
re-queues only the running jobs whose worker is gone. A failing stage leaves the job
``failed`` with the reason (and the device, for a capture) and ``next_stage`` at that stage,
so a retry runs from there.
"""
from __future__ import annotations

import logging
import os
import socket
import threading
import time
import traceback
from pathlib import Path
from typing import Any

from pipeline.stage import write_json
from station.db import Job, LeaseLost, Owner, Store
from station.rig import close_backend
from station.rig_duties import ESTOP_INPUT_RETRY_S, ESTOP_WATCH_S, HARDWARE_ESTOP_REASON, RigDuties
from station.stages import (Stage, clear_leftovers, commit_run, compose_report, drop_run, first_unfinished, load_stages,
                            open_run, stage_failure)

__all__ = ["ESTOP_INPUT_RETRY_S", "ESTOP_WATCH_S", "EXIT_PARENT_GONE", "HARDWARE_ESTOP_REASON", "ROLES", "Worker",
           "run_workers"]

log = logging.getLogger("station.worker")

ROLES = ("capture", "process", "all")


def _min_confidence(report: dict[str, Any]) -> float | None:
    conf = report.get("confidence")
    vals = [float(v) for v in (conf.values() if isinstance(conf, dict) else []) if isinstance(v, (int, float))]
    return min(vals) if vals else None


class Worker(RigDuties):
    """One worker loop. ``stages`` defaults to the list named by ``settings.stages``; the rig's
    side of the capture role (the e-stop, the devices' health, the watched capture) is
    `station.rig_duties.RigDuties`'."""

    def __init__(self, settings, store: Store | None = None, role: str = "all", stages: list[Stage] | None = None,
                 name: str | None = None):
        if role not in ROLES:
            raise ValueError(f"worker role {role!r}: expected one of {', '.join(ROLES)}")
        self.settings = settings
        self.store = store or Store(settings.db_url)
        self.role = role
        self.stages = stages if stages is not None else load_stages(settings.stages)
        self.name = name or f"{socket.gethostname()}:{os.getpid()}:{role}:{threading.get_ident() % 10000}"
        self.owner = Owner.here(self.name)
        self._held: tuple[int, int, str | None] | None = None   # job id, generation, running stage
        self._run_dir: Path | None = None
        self._estop_handled = False
        self._estop_count: int | None = None      # the trigger box's e-stop input count, last read
        self._estop_input_retry_at = 0.0
        self._stop: threading.Event | None = None
        self._next_health = 0.0
        self.jobs_run = 0

    # ------------------------------------------------------------------ loop
    def run(self, stop: threading.Event) -> None:
        self._stop = stop
        log.info("worker %s started (%s)", self.name, self.role)
        while not stop.is_set():
            try:
                did = self.run_once()
            except Exception:  # noqa: BLE001 - a worker must not die on one bad job
                log.exception("worker %s: unexpected error", self.name)
                did = False
            if not did:
                stop.wait(self.settings.poll_s)
        log.info("worker %s stopped", self.name)

    def run_once(self) -> bool:
        """Run one job if one is waiting; returns whether one ran."""
        rig_role = self.role in ("capture", "all")
        if rig_role:
            self._rig_housekeeping()
        job = None
        if rig_role and self.store.flag("estop") is None:
            job = self.store.claim(self.owner, capture=True, lease_s=self.settings.lease_s)
        if job is None and self.role in ("process", "all"):
            job = self.store.claim(self.owner, capture=False, lease_s=self.settings.lease_s)
        if job is None:
            return False
        self.run_job(job)
        self.jobs_run += 1
        return True

    # ------------------------------------------------------------------ one job
    def run_job(self, job: Job) -> None:
        """Run the stages of ``job`` (as `Store.claim` returned it: this worker's lease of its
        ``generation``) from its first unfinished one."""
        gen = job.generation
        job_dir = Path(job.folder)
        self._held = (job.id, gen, job.next_stage)
        beat, lost = threading.Event(), threading.Event()
        hb = threading.Thread(target=self._heartbeat, args=(job.id, gen, beat, lost), daemon=True)
        hb.start()
        st: Stage | None = None
        try:
            if job.crashes >= self.settings.max_crashes:
                self._fail_crashed(job, gen)
                return
            job_dir.mkdir(parents=True, exist_ok=True)
            if not (job_dir / "job.json").is_file():
                write_json(job_dir / "job.json", {"id": job.id, "sku": job.sku, "name": job.name, "source": job.source})
            names = [s.name for s in self.stages]
            start = first_unfinished(job_dir, self.stages)   # resume after the last finished stage
            timings = dict(job.timings or {})
            for st in self.stages[names.index(start):] if start else []:
                if lost.is_set():
                    raise self._lost(job.id, gen)
                if ((self._stop is not None and self._stop.is_set())        # stopping: hand the job back
                        or (st.name == "capture" and self.role == "process")   # or on to the other role,
                        or (st.name != "capture" and self.role == "capture")):
                    # between two stages: it resumes here
                    if not self.store.release(job.id, gen, state="queued", next_stage=st.name):
                        raise self._lost(job.id, gen)
                    return
                self._held = (job.id, gen, st.name)
                self._commit(job.id, gen, state=st.state, stage=st.name, next_stage=st.name, error=None,
                             failed_stage=None, failed_device=None)
                clear_leftovers(job_dir, [st.name], gen, idle_s=self.settings.lease_s)
                t0 = time.perf_counter()
                run = self._run_dir = open_run(job_dir, st.name, gen, {"pid": self.owner.pid, "host": self.owner.host,
                                                                       "boot": self.owner.boot, "worker": self.name})
                try:
                    try:
                        if st.name == "capture":
                            self._capture(run, st)
                        else:
                            st.run(run, self.settings)
                    except Exception:
                        commit_run(run, job_dir, st.name, lambda: self._fence(job.id, gen), failed=True)
                        raise
                    commit_run(run, job_dir, st.name, lambda: self._fence(job.id, gen))
                except LeaseLost:
                    raise
                except Exception as exc:  # noqa: BLE001 - every error becomes the job's reason
                    self._fail(job.id, gen, st, exc, timings, time.perf_counter() - t0, run)
                    return
                finally:
                    self._run_dir = None
                    drop_run(run)
                timings[st.name] = round(time.perf_counter() - t0, 3)
                later = names[names.index(st.name) + 1:]
                self._commit(job.id, gen, timings=timings, next_stage=later[0] if later else None)
            self._finish(job.id, gen, job_dir, timings)
        except LeaseLost as exc:
            log.warning("worker %s: %s; it drops what it was doing (stage %s) and stops working on the job",
                        self.name, exc, st.name if st is not None else "-")
        finally:
            beat.set()
            hb.join(timeout=5)
            self._held = None

    def _commit(self, job_id: int, gen: int, **values: Any) -> None:
        """A change of the job's row by its owner of ``gen``; `LeaseLost` when it is not that any more."""
        if not self.store.commit(job_id, gen, **values):
            raise self._lost(job_id, gen)

    def _fence(self, job_id: int, gen: int) -> None:
        """Check, atomically in SQL, that the job is still this worker's (and extend the lease)
        before anything of a stage's is written into its folder; `LeaseLost` when it is not."""
        if not self.store.heartbeat(job_id, gen):
            raise self._lost(job_id, gen)

    def _lost(self, job_id: int, gen: int) -> LeaseLost:
        cur = self.store.get(job_id)
        if cur is None:
            return LeaseLost(f"job {job_id} no longer exists")
        holder = f"taken over by {cur.worker}" if cur.worker else f"handed back ({cur.state})"
        return LeaseLost(f"job {job_id} is no longer this worker's: {holder}, generation {cur.generation} "
                         f"(this worker held {gen})")

    def abandon(self, reason: str) -> None:
        """Hand the job this worker runs back to the queue at the stage it was running, at once
        (the running stage's result will be refused): the worker's process is about to exit."""
        held = self._held
        if held is None:
            return
        job_id, gen, stage = held
        if self.store.release(job_id, gen, state="queued", next_stage=stage):
            log.warning("worker %s: %s: job %s handed back (it resumes at %s)", self.name, reason, job_id, stage)
        drop_run(self._run_dir)

    def _heartbeat(self, job_id: int, gen: int, stop: threading.Event, lost: threading.Event) -> None:
        period = max(0.1, self.settings.lease_s / 3.0)
        while not stop.wait(period):
            run = self._run_dir
            if run is not None:
                try:
                    os.utime(run)          # the run's folder is alive (`station.stages.clear_leftovers`)
                except OSError:
                    pass
            if lost.is_set():
                continue
            try:
                ok = self.store.heartbeat(job_id, gen)
            except Exception:  # noqa: BLE001
                log.exception("heartbeat of job %s", job_id)
                continue
            if not ok and not stop.is_set():
                lost.set()
                log.warning("worker %s: job %s was taken over by another worker (generation %d is not the job's "
                            "any more): this worker stops working on it", self.name, job_id, gen)

    def _fail(self, job_id: int, gen: int, st: Stage, exc: Exception, timings: dict, dt: float,
              run: Path | None = None) -> None:
        device = getattr(exc, "device", None)
        failure = stage_failure(st.name, exc)
        if run is not None:
            # the stage ran in its run folder: the paths it names are the job folder's
            run = Path(run)
            failure.record["message"] = (failure.record["message"].replace(str(run), str(run.parent))
                                         .replace(f"{run.name}/", "").replace(run.name, "the job folder"))
        reason = failure.record["message"]
        self._fence(job_id, gen)
        if "traceback" in failure.record:  # not one of our errors
            log.error("job %s stage %s:\n%s", job_id, st.name, traceback.format_exc())
        timings = dict(timings, **{st.name: round(dt, 3)})
        if st.name != "capture":
            # the report keeps what the stages before found, with the failure named
            try:
                job = self.store.get(job_id)
                job_dir = Path(job.folder)
                if job_dir.is_dir():
                    write_json(job_dir / "report.json", compose_report(job_dir, self.stages, job.public(),
                                                                       error=failure.record))
            except Exception:  # noqa: BLE001 - the job's state below is what must not be lost
                log.exception("report of failed job %s", job_id)
        if not self.store.release(job_id, gen, state="failed", error=f"{st.name}: {reason}", failed_stage=st.name,
                                  failed_device=device, next_stage=st.name, timings=timings, crashes=0,
                                  finished_at=time.time()):
            raise self._lost(job_id, gen)
        if st.name == "capture":
            self._next_health = 0.0

    def _fail_crashed(self, job: Job, gen: int) -> None:
        """Fail a job whose workers crashed ``max_crashes`` times on it, with that reason."""
        stage = job.stage or job.next_stage or "?"
        reason = (f"the worker crashed {job.crashes} times on this job (last in stage {stage}); it is not run "
                  f"again by itself (max_crashes = {self.settings.max_crashes}): see the workers' log for the "
                  f"cause, then retry it")
        log.error("job %s: %s", job.id, reason)
        self._fence(job.id, gen)
        job_dir = Path(job.folder)
        try:
            if job_dir.is_dir() and stage != "capture":
                error = {"stage": stage, "type": "WorkerCrashed", "message": reason}
                write_json(job_dir / "report.json", compose_report(job_dir, self.stages, job.public(), error=error))
        except Exception:  # noqa: BLE001
            log.exception("report of failed job %s", job.id)
        if not self.store.release(job.id, gen, state="failed", error=reason, failed_stage=stage, failed_device=None,
                                  next_stage=job.next_stage or stage, crashes=0, finished_at=time.time()):
            raise self._lost(job.id, gen)

    def _finish(self, job_id: int, gen: int, job_dir: Path, timings: dict) -> None:
        job = self.store.get(job_id)
        report = compose_report(job_dir, self.stages, job.public())
        self._fence(job_id, gen)
        if report.get("written_by") == "station":
            write_json(job_dir / "report.json", report)
        conf = _min_confidence(report)
        # the stages decide the review (a catalogable product's first and second levels are
        # weighed by the measure stage's calibrated review); the station's floor is on the
        # catalogable decision alone
        conf_by_stage = report.get("confidence")
        cat = conf_by_stage.get("catalogable") if isinstance(conf_by_stage, dict) else None
        review = (report.get("catalogable") is False or bool(report.get("needs_review"))
                  or (isinstance(cat, (int, float)) and cat < self.settings.review_confidence))
        if not self.store.release(job_id, gen, state="needs_review" if review else "done", next_stage=None, stage=None,
                                  archetype=report.get("archetype"), confidence=conf, timings=timings, crashes=0,
                                  finished_at=time.time()):
            raise self._lost(job_id, gen)
        clear_leftovers(job_dir, [], gen + 1, idle_s=self.settings.lease_s)


#: Exit status of a worker process whose service process is gone.
EXIT_PARENT_GONE = 3


def run_workers(settings, role: str, count: int = 1, stop: threading.Event | None = None,
                parent_pid: int | None = None) -> None:
    """Run ``count`` workers of ``role`` as threads until ``stop`` is set (the `station worker` command).

    ``parent_pid``: the process that started this one (`station serve`). When it is gone,
    however it died, the workers hand their jobs back at once and the process exits
    (`EXIT_PARENT_GONE`) without waiting for the stage running: a worker of a service that
    is gone never goes on with a job that the service's next start gives to another."""
    stop = stop or threading.Event()
    store = Store(settings.db_url)
    host, pid = socket.gethostname(), os.getpid()
    workers = [Worker(settings, store, role, name=f"{host}:{pid}:{role}:{i}") for i in range(count)]
    if parent_pid is not None:
        threading.Thread(target=_watch_parent, args=(parent_pid, workers), name="parent-watch", daemon=True).start()
    threads = [threading.Thread(target=w.run, args=(stop,), name=f"worker-{i}", daemon=True)
               for i, w in enumerate(workers)]
    for t in threads:
        t.start()
    try:
        while any(t.is_alive() for t in threads):
            stop.wait(0.5)
            if stop.is_set():
                break
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=30)
        close_backend()
        store.close()


def _watch_parent(parent_pid: int, workers: list[Worker], period_s: float = 0.2) -> None:
    """Until the parent process is gone (this process is handed to another parent); then hand
    every job back and exit at once."""
    while os.getppid() == parent_pid:
        time.sleep(period_s)
    reason = f"the service process {parent_pid} is gone"
    log.warning("worker process %s: %s: handing its jobs back and exiting", os.getpid(), reason)
    for w in workers:
        try:
            w.abandon(reason)
        except Exception:  # noqa: BLE001 - exit anyway: the lease then expires
            log.exception("worker %s: handing its job back", w.name)
    if any(w.role in ("capture", "all") for w in workers):
        t = threading.Thread(target=close_backend, daemon=True)   # the rig's devices, if it can be quick
        t.start()
        t.join(timeout=2)
    logging.shutdown()
    os._exit(EXIT_PARENT_GONE)
