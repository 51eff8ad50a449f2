"""Workers: take jobs from the queue and run their stages in order, one job at a time.

Roles:
- ``capture``: the one process that owns the rig. Takes jobs waiting for their capture, in
  order, captures them and hands them on to processing; switches the lights off when the
  e-stop is engaged, refuses to capture until it is cleared, and reports device health.
- ``process``: runs the pipeline stages of captured jobs (``settings.workers`` of them).
- ``all``: both in one loop (a single-process station, and the tests).

A job resumes at its first unfinished stage (`station.stages.first_unfinished`), so a worker
that dies mid-job loses at most the stage it was running: another worker takes the job over
when its heartbeat is ``settings.lease_s`` old, and ``station serve`` re-queues running jobs
when it starts. A failing stage leaves the job ``failed`` with the reason (and the device,
for a capture) and ``next_stage`` at that stage, so a retry runs from there.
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
from station.db import Store
from station.stages import Stage, compose_report, first_unfinished, load_stages, stage_failure

log = logging.getLogger("station.worker")

ROLES = ("capture", "process", "all")


def _min_confidence(report: dict[str, Any]) -> float | None:
    conf = report.get("confidence")
    vals = [float(v) for v in (conf.values() if isinstance(conf, dict) else []) if isinstance(v, (int, float))]
    return min(vals) if vals else None


class Worker:
    """One worker loop. ``stages`` defaults to the list named by ``settings.stages``."""

    def __init__(self, settings, store: Store | None = None, role: str = "all", stages: list[Stage] | None = None,
                 name: str | None = None):
        if role not in ROLES:
            raise ValueError(f"worker role {role!r}: expected one of {', '.join(ROLES)}")
        self.settings = settings
        self.store = store or Store(settings.db_url)
        self.role = role
        self.stages = stages if stages is not None else load_stages(settings.stages)
        self.name = name or f"{socket.gethostname()}:{os.getpid()}:{role}:{threading.get_ident() % 10000}"
        self._estop_handled = False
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
            job = self.store.claim(self.name, capture=True, lease_s=self.settings.lease_s)
        if job is None and self.role in ("process", "all"):
            job = self.store.claim(self.name, capture=False, lease_s=self.settings.lease_s)
        if job is None:
            return False
        self.run_job(job.id)
        self.jobs_run += 1
        return True

    def _rig_housekeeping(self) -> None:
        engaged = self.store.flag("estop") is not None
        if engaged and not self._estop_handled:
            self._with_rig(lambda rig: rig.lights_off())
            self._estop_handled = True
            self._next_health = 0.0
        elif not engaged:
            self._estop_handled = False
        if time.monotonic() >= self._next_health:
            self.report_health()

    def _with_rig(self, fn) -> Any:
        from drivers.errors import DriverError

        from station.rig import backend

        try:
            return fn(backend(self.settings))
        except DriverError as exc:
            log.warning("rig: %s", exc)
            return None

    def report_health(self) -> None:
        from station.rig import backend

        try:
            reports = backend(self.settings).health()
        except Exception as exc:  # noqa: BLE001 - an unreachable rig is a health report too
            reports = [{"name": "rig", "kind": "rig", "ok": False, "error": str(exc)}]
        self.store.set_devices(reports)
        self._next_health = time.monotonic() + self.settings.health_s

    # ------------------------------------------------------------------ one job
    def run_job(self, job_id: int) -> None:
        job = self.store.get(job_id)
        job_dir = Path(job.folder)
        job_dir.mkdir(parents=True, exist_ok=True)
        if not (job_dir / "job.json").is_file():
            write_json(job_dir / "job.json", {"id": job.id, "sku": job.sku, "name": job.name, "source": job.source})
        names = [s.name for s in self.stages]
        start = first_unfinished(job_dir, self.stages)   # resume after the last finished stage
        timings = dict(job.timings or {})
        beat = threading.Event()
        hb = threading.Thread(target=self._heartbeat, args=(job_id, beat), daemon=True)
        hb.start()
        try:
            for st in self.stages[names.index(start):] if start else []:
                if self._stop is not None and self._stop.is_set():
                    # stopping: hand the job back between two stages; it resumes here
                    self.store.update(job_id, state="queued", next_stage=st.name, worker=None, heartbeat_at=None)
                    return
                if st.name == "capture" and self.role == "process":
                    self.store.update(job_id, state="queued", next_stage="capture", worker=None, heartbeat_at=None)
                    return
                if st.name != "capture" and self.role == "capture":
                    self.store.update(job_id, state="queued", next_stage=st.name, worker=None, heartbeat_at=None)
                    return
                self.store.update(job_id, state=st.state, stage=st.name, next_stage=st.name, error=None,
                                  failed_stage=None, failed_device=None)
                _clear_leftovers(job_dir, st.name)
                t0 = time.perf_counter()
                try:
                    if st.name == "capture":
                        self._capture(job_dir, st)
                    else:
                        st.run(job_dir, self.settings)
                except Exception as exc:  # noqa: BLE001 - every error becomes the job's reason
                    self._fail(job_id, st, exc, timings, time.perf_counter() - t0)
                    return
                timings[st.name] = round(time.perf_counter() - t0, 3)
                later = names[names.index(st.name) + 1:]
                self.store.update(job_id, timings=timings, next_stage=later[0] if later else None)
            self._finish(job_id, job_dir, timings)
        finally:
            beat.set()
            hb.join(timeout=5)

    def _capture(self, job_dir: Path, st: Stage) -> None:
        """The capture stage, watched: an e-stop engaged meanwhile switches the lights off at
        once (the light driver is thread-safe) and fails the capture, which is kept."""
        from station.errors import EstopEngaged

        tripped, done = threading.Event(), threading.Event()

        def watch() -> None:
            while not done.wait(0.1):
                if self.store.flag("estop") is not None:
                    tripped.set()
                    self._with_rig(lambda rig: rig.lights_off())
                    self._estop_handled = True
                    return

        # A worker that only captures hands no frames on: the stages after it run elsewhere.
        self._with_rig(lambda rig: setattr(rig, "keep_frames", self.role == "all"))
        w = threading.Thread(target=watch, daemon=True, name="estop-watch")
        w.start()
        try:
            st.run(job_dir, self.settings)
        finally:
            done.set()
            w.join(timeout=5)
        if tripped.is_set():
            n = 1 + sum(1 for _ in job_dir.glob("capture-failed-*"))
            if (job_dir / "capture").is_dir():
                (job_dir / "capture").rename(job_dir / f"capture-failed-{n}")
            raise EstopEngaged(f"the e-stop was engaged during the capture: lights switched off, the capture "
                               f"is kept in capture-failed-{n}/; clear the e-stop and retry")

    def _heartbeat(self, job_id: int, stop: threading.Event) -> None:
        period = max(0.1, self.settings.lease_s / 3.0)
        while not stop.wait(period):
            try:
                self.store.heartbeat(self.name, job_id)
            except Exception:  # noqa: BLE001
                log.exception("heartbeat of job %s", job_id)

    def _fail(self, job_id: int, st: Stage, exc: Exception, timings: dict, dt: float) -> None:
        device = getattr(exc, "device", None)
        failure = stage_failure(st.name, exc)
        reason = failure.record["message"]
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
        self.store.update(job_id, state="failed", error=f"{st.name}: {reason}", failed_stage=st.name,
                          failed_device=device, next_stage=st.name, timings=timings, worker=None,
                          heartbeat_at=None, finished_at=time.time())
        if st.name == "capture":
            self._next_health = 0.0

    def _finish(self, job_id: int, job_dir: Path, timings: dict) -> None:
        job = self.store.get(job_id)
        report = compose_report(job_dir, self.stages, job.public())
        if report.get("written_by") == "station":
            write_json(job_dir / "report.json", report)
        conf = _min_confidence(report)
        review = (report.get("catalogable") is False or bool(report.get("needs_review"))
                  or (conf is not None and conf < self.settings.review_confidence))
        self.store.update(job_id, state="needs_review" if review else "done", next_stage=None, stage=None,
                          archetype=report.get("archetype"), confidence=conf, timings=timings, worker=None,
                          heartbeat_at=None, finished_at=time.time())


def _clear_leftovers(job_dir: Path, name: str) -> None:
    """Remove the temporary folders a stage killed mid-run left behind (`pipeline.stage.open_stage`)."""
    import shutil

    for p in list(job_dir.glob(f".{name}.tmp-*")) + list(job_dir.glob(f".{name}.old-*")):
        shutil.rmtree(p, ignore_errors=True)


def run_workers(settings, role: str, count: int = 1, stop: threading.Event | None = None) -> None:
    """Run ``count`` workers of ``role`` as threads until ``stop`` is set (the `station worker` command)."""
    stop = stop or threading.Event()
    store = Store(settings.db_url)
    workers = [Worker(settings, store, role) for _ in range(count)]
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
        from station.rig import close_backend

        close_backend()
        store.close()
