"""Operator actions on jobs: capture, upload, retry, re-run from a stage, override, review.

Each checks the job's state and raises `JobError` (with the HTTP status) naming what was
wrong; nothing here runs a stage (the workers do).
"""
from __future__ import annotations

import json
import re
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from pipeline.stage import write_json
from station.db import ACTIVE_STATES, Job, Store
from station.errors import EstopEngaged, JobError
from station.stages import Stage, first_unfinished

SKU_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._\-/]{0,127}$")


def check_sku(sku: str) -> str:
    sku = (sku or "").strip()
    if not SKU_RE.match(sku):
        raise JobError(f"SKU {sku!r} is not valid: expected 1-128 letters, digits, '.', '_', '-' or '/', "
                       "starting with a letter or digit", 422)
    return sku


def _job_meta(job: Job) -> dict[str, Any]:
    return {"id": job.id, "sku": job.sku, "name": job.name, "source": job.source}


def new_capture(store: Store, settings, sku: str, name: str = "") -> Job:
    """Queue a capture of the product on the plate (the capture worker fires the rig)."""
    sku = check_sku(sku)
    if store.flag("estop") is not None:
        raise EstopEngaged("the rig e-stop is engaged: captures are refused until it is cleared")
    name = (name or "").strip()[:256] or (store.sku_name(sku) or "")
    job = store.create_job(sku, name, "rig", "capture", str(settings.jobs_dir.resolve()))
    folder = Path(job.folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_json(folder / "job.json", _job_meta(job))
    return job


def new_upload(store: Store, settings, stages: list[Stage], archive: Path, filename: str, sku: str,
               name: str = "") -> Job:
    """A job from an uploaded capture archive (checked by `station.uploads.unpack`)."""
    from station.uploads import unpack

    sku = check_sku(sku)
    tmp_root = settings.data_dir / "tmp"
    tmp_root.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="upload-", dir=tmp_root))
    try:
        root = unpack(archive, work / "x", int(settings.max_unpacked_mb * 2**20), settings.max_members)
        job = store.create_job(sku, (name or "").strip()[:256], "upload", stages[1].name if len(stages) > 1 else "",
                               str(settings.jobs_dir.resolve()))
        folder = Path(job.folder)
        folder.mkdir(parents=True, exist_ok=True)
        write_json(folder / "job.json", _job_meta(job))
        images = sorted(p.name for p in (root / "images").rglob("*") if p.is_file())
        write_json(root / "stage.json", {
            "stage": "capture", "version": 1, "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "inputs": {"upload": filename}, "config": {}, "outputs": {"images": "images", "rig": "rig.json"},
            "results": {"views": len(images), "uploaded": True}, "timings_s": {"total": 0.0}, "warnings": [],
        })
        shutil.move(str(root), str(folder / "capture"))
        if len(stages) <= 1:
            store.update(job.id, next_stage=None)
        return store.get(job.id)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _job(store: Store, job_id: int) -> Job:
    job = store.get(job_id)
    if job is None:
        raise JobError(f"job {job_id} does not exist", 404)
    return job


def retry(store: Store, stages: list[Stage], job_id: int) -> Job:
    """Queue a failed job again; it resumes at its first unfinished stage."""
    job = _job(store, job_id)
    if job.state != "failed":
        raise JobError(f"job {job_id} is {job.state}; only a failed job can be retried", 409)
    nxt = first_unfinished(Path(job.folder), stages)
    store.update(job_id, state="queued", next_stage=nxt, error=None, failed_stage=None, failed_device=None,
                 attempts=job.attempts + 1, worker=None, heartbeat_at=None, finished_at=None)
    return store.get(job_id)


def rerun(store: Store, stages: list[Stage], job_id: int, stage: str) -> Job:
    """Queue ``job_id`` again from ``stage``: that stage and every later one run again.

    The earlier outputs of those stages are removed; a re-capture keeps the old capture as
    ``capture-previous-<n>`` (a capture is never lost).
    """
    job = _job(store, job_id)
    names = [s.name for s in stages]
    if stage not in names:
        raise JobError(f"stage {stage!r} does not exist; expected one of {', '.join(names)}", 422)
    if job.state in ACTIVE_STATES or job.state == "queued":
        raise JobError(f"job {job_id} is {job.state}; wait until it has finished or failed", 409)
    if stage == "capture" and job.source != "rig":
        raise JobError(f"job {job_id} was uploaded; it cannot be captured again, re-run from "
                       f"{names[1] if len(names) > 1 else 'a later stage'}", 409)
    folder = Path(job.folder)
    for name in names[names.index(stage):]:
        d = folder / name
        if not d.exists():
            continue
        if name == "capture":
            n = 1 + sum(1 for _ in folder.glob("capture-previous-*"))
            d.rename(folder / f"capture-previous-{n}")
        else:
            shutil.rmtree(d)
    (folder / "report.json").unlink(missing_ok=True)
    store.update(job_id, state="queued", next_stage=first_unfinished(folder, stages), error=None, failed_stage=None,
                 failed_device=None, review=None, review_note=None, worker=None, heartbeat_at=None, finished_at=None)
    return store.get(job_id)


def _check_override(archetype: str | None, parameters: dict[str, float] | None) -> None:
    if archetype is not None and not re.fullmatch(r"\d{6}", archetype):
        raise JobError(f"archetype {archetype!r}: expected a six-digit catalog code", 422)
    for k, v in (parameters or {}).items():
        if not isinstance(v, (int, float)) or v != v:
            raise JobError(f"parameter {k!r} = {v!r}: expected a number (mm)", 422)
    if archetype is None:
        return
    try:
        import catalog
    except ImportError:
        return
    try:
        arch = catalog.get(archetype)
    except catalog.UnknownArchetype as exc:
        raise JobError(f"archetype {archetype!r} is not in the catalog: {exc}", 422) from None
    known = {p.name: p for p in arch.params}
    for k, v in (parameters or {}).items():
        if k not in known:
            raise JobError(f"archetype {archetype} has no parameter {k!r}; its parameters are "
                           f"{', '.join(known)}", 422)
        p = known[k]
        if not p.min <= v <= p.max:
            raise JobError(f"parameter {k} = {v} is out of range for archetype {archetype}: "
                           f"expected [{p.min}, {p.max}] {p.unit}", 422)


def override(store: Store, stages: list[Stage], job_id: int, archetype: str | None,
             parameters: dict[str, float] | None) -> Job:
    """Record the operator's archetype and/or parameters (``overrides.json``) and re-model."""
    job = _job(store, job_id)
    if archetype is None and not parameters:
        raise JobError("give an archetype, parameters, or both", 422)
    _check_override(archetype, parameters)
    remodel = [s.name for s in stages if s.remodel]
    if not remodel:
        raise JobError("this station has no model stage to re-model with", 409)
    if job.state in ACTIVE_STATES or job.state == "queued":
        raise JobError(f"job {job_id} is {job.state}; wait until it has finished or failed", 409)
    folder = Path(job.folder)
    cur: dict[str, Any] = {}
    if (folder / "overrides.json").is_file():
        cur = json.loads((folder / "overrides.json").read_text())
    if archetype is not None:
        if cur.get("archetype") != archetype:
            cur["parameters"] = {}
        cur["archetype"] = archetype
    cur.setdefault("parameters", {}).update({k: float(v) for k, v in (parameters or {}).items()})
    cur["updated_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    write_json(folder / "overrides.json", cur)
    # a new archetype is measured again; new parameters only re-model
    return rerun(store, stages, job_id, remodel[0] if archetype is not None else remodel[-1])


def review(store: Store, job_id: int, decision: str, note: str | None = None) -> Job:
    job = _job(store, job_id)
    if decision not in ("approve", "reject"):
        raise JobError(f"decision {decision!r}: expected 'approve' or 'reject'", 422)
    if job.state not in ("done", "needs_review"):
        raise JobError(f"job {job_id} is {job.state}; only a finished job can be approved or rejected", 409)
    store.update(job_id, review="approved" if decision == "approve" else "rejected", review_note=note,
                 state="done" if decision == "approve" else "needs_review")
    return store.get(job_id)


def report(job: Job) -> dict[str, Any] | None:
    p = Path(job.folder) / "report.json"
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None
