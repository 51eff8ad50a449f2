"""Operator actions on jobs: capture, upload, retry, re-run from a stage, override (and clear
it), review.

Each checks the job's state and raises `JobError` (with the HTTP status) naming what was
wrong; nothing here runs a stage (the workers do).
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from pipeline.stage import write_json
from station.db import ACTIVE_STATES, Job, Store
from station.errors import EstopEngaged, JobError
from station.stages import Stage, first_unfinished, read_doc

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
        root = unpack(archive, work / "x", int(settings.max_unpacked_mb * 2**20), settings.max_members,
                      max_image_px=int(settings.max_image_megapixels * 1e6),
                      max_capture_px=int(settings.max_capture_megapixels * 1e6))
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


def write_overrides(path: Path, doc: dict[str, Any]) -> None:
    """Write ``overrides.json`` atomically, as standard JSON (no NaN or Infinity)."""
    text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _finite_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _context(job: Job, folder: Path, cur: dict[str, Any]) -> tuple[str | None, dict[str, Any] | None]:
    """The archetype the job's model is of (the operator's, else the one it was built or measured
    as) and the values its parameters have now (None when none were measured for it)."""
    rep = read_doc(folder / "report.json")
    meas = read_doc(folder / "measure" / "measurements.json")
    code = cur.get("archetype") or rep.get("archetype") or job.archetype or meas.get("archetype")
    base = None
    if code and rep.get("archetype") == code and isinstance(rep.get("parameters"), dict) and rep["parameters"]:
        base = dict(rep["parameters"])
    elif code and meas.get("archetype") == code and isinstance(meas.get("parameters"), dict):
        base = dict(meas["parameters"])
    if base is not None and isinstance(cur.get("parameters"), dict) and cur.get("archetype") in (None, code):
        base.update({k: v for k, v in cur["parameters"].items() if _finite_number(v)})
    return (str(code) if code else None), base


def check_override(archetype: str | None, parameters: dict[str, Any] | None, job_archetype: str | None = None,
                   current: dict[str, Any] | None = None) -> str | None:
    """Check an operator's override against the catalog: the archetype (``archetype``, else the
    job's ``job_archetype``) must exist, and each parameter must be one of its parameters, a
    finite number (not true/false), within its range and within its constraints given the other
    values (``current``: the values the job's model has now; without them, for an archetype
    not measured yet, the constraints are left to the model stage). Raises JobError (422)
    naming the field; returns the archetype the parameters were checked against."""
    if archetype is not None and not re.fullmatch(r"\d{6}", archetype):
        raise JobError(f"archetype {archetype!r}: expected a six-digit catalog code", 422)
    parameters = parameters or {}
    if not isinstance(parameters, dict):
        raise JobError("parameters: expected an object of parameter name -> value", 422)
    for k, v in parameters.items():
        if not _finite_number(v):
            raise JobError(f"parameter {k!r} = {json.dumps(v) if not isinstance(v, float) else v!r}: "
                           "expected a finite number", 422)
    code = archetype or job_archetype
    if code is None:
        if parameters:
            raise JobError("parameters: the job has no archetype to check them against; give the archetype too", 422)
        return None
    try:
        import catalog
    except ImportError:
        return code
    try:
        arch = catalog.get(code)
    except catalog.UnknownArchetype as exc:
        raise JobError(f"archetype {code!r} is not in the catalog: {exc}", 422) from None
    known = {p.name: p for p in arch.params}
    for k, v in parameters.items():
        if k not in known:
            raise JobError(f"parameter {k!r}: archetype {code} has no such parameter; its parameters are "
                           f"{', '.join(known)}", 422)
        p = known[k]
        if not p.min <= v <= p.max:
            raise JobError(f"parameter {k} = {v:g} is out of range for archetype {code}: "
                           f"expected [{p.min}, {p.max}] {p.unit}", 422)
    if current is None:
        return code
    values = {**arch.defaults(), **{k: float(v) for k, v in current.items() if k in known and _finite_number(v)},
              **{k: float(v) for k, v in parameters.items()}}
    for k, v in parameters.items():
        p = known[k]
        for bound, worse, word in ((p.lo, lambda x, b: x < b - 1e-9, "at least"), (p.hi, lambda x, b: x > b + 1e-9, "at most")):
            if bound is None:
                continue
            try:
                b = float(bound.fn(values))
            except (KeyError, ValueError, ArithmeticError):
                continue
            if worse(float(v), b):
                raise JobError(f"parameter {k} = {v:g} {p.unit} must be {word} {b:.6g} {p.unit} for archetype {code} "
                               f"({bound.text}), given the job's other values", 422)
    return code


def _remodel_stages(stages: list[Stage]) -> list[str]:
    remodel = [s.name for s in stages if s.remodel]
    if not remodel:
        raise JobError("this station has no model stage to re-model with", 409)
    return remodel


def _finished(job: Job) -> None:
    if job.state in ACTIVE_STATES or job.state == "queued":
        raise JobError(f"job {job.id} is {job.state}; wait until it has finished or failed", 409)


def override(store: Store, stages: list[Stage], job_id: int, archetype: str | None,
             parameters: dict[str, float] | None) -> Job:
    """Record the operator's archetype and/or parameters (``overrides.json``) and re-model.
    Every parameter is checked against the archetype's schema (`check_override`): the one
    given, else the job's."""
    job = _job(store, job_id)
    if archetype is None and not parameters:
        raise JobError("give an archetype, parameters, or both", 422)
    folder = Path(job.folder)
    cur = read_doc(folder / "overrides.json")
    job_code, current = _context(job, folder, cur)
    code = check_override(archetype, parameters, job_code, current if archetype in (None, job_code) else None)
    remodel = _remodel_stages(stages)
    _finished(job)
    if archetype is not None:
        if cur.get("archetype") != archetype:
            cur["parameters"] = {}
        cur["archetype"] = archetype
    kept = cur.get("parameters") if isinstance(cur.get("parameters"), dict) else {}
    try:
        import catalog

        names = set(catalog.get(code).schema.names()) if code else None
    except Exception:  # noqa: BLE001 - without the catalog (or the archetype) every name is kept
        names = None
    # earlier overrides that no longer apply (another archetype's names, values that are not numbers) go
    cur["parameters"] = {k: float(v) for k, v in kept.items() if _finite_number(v) and (names is None or k in names)}
    cur["parameters"].update({k: float(v) for k, v in (parameters or {}).items()})
    cur["updated_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    write_overrides(folder / "overrides.json", cur)
    # a new archetype is measured again; new parameters only re-model
    return rerun(store, stages, job_id, remodel[0] if archetype is not None else remodel[-1])


def clear_override(store: Store, stages: list[Stage], job_id: int) -> Job:
    """Remove the operator's overrides and re-model from the measured values (measured again
    where the operator had named the archetype)."""
    job = _job(store, job_id)
    remodel = _remodel_stages(stages)
    _finished(job)
    path = Path(job.folder) / "overrides.json"
    if not path.is_file():
        raise JobError(f"job {job_id} has no overrides to clear", 409)
    cur = read_doc(path)
    measure_again = not cur or bool(cur.get("archetype"))
    path.unlink()
    return rerun(store, stages, job_id, remodel[0] if measure_again else remodel[-1])


def has_model(job: Job) -> bool:
    """Whether the job's report names a model file that exists."""
    folder = Path(job.folder)
    outs = (read_doc(folder / "report.json").get("outputs") or {})
    return any(isinstance(outs.get(k), str) and (folder / outs[k]).is_file() for k in ("glb", "step", "stl", "obj"))


def review(store: Store, job_id: int, decision: str, note: str | None = None) -> Job:
    """Approve (``done``; only a job with a model) or reject (``rejected``) a finished job."""
    job = _job(store, job_id)
    if decision not in ("approve", "reject"):
        raise JobError(f"decision {decision!r}: expected 'approve' or 'reject'", 422)
    if job.state not in ("done", "needs_review", "rejected"):
        raise JobError(f"job {job_id} is {job.state}; only a finished job can be approved or rejected", 409)
    if decision == "approve" and not has_model(job):
        rep = report(job) or {}
        why = "the product is not catalogable" if rep.get("catalogable") is False else "no model was built"
        raise JobError(f"job {job_id} has no model to approve ({why}); reject it, or name an archetype and "
                       "re-model", 409)
    store.update(job_id, review="approved" if decision == "approve" else "rejected", review_note=note,
                 state="done" if decision == "approve" else "rejected")
    return store.get(job_id)


def report(job: Job) -> dict[str, Any] | None:
    p = Path(job.folder) / "report.json"
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None
