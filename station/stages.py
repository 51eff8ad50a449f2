"""The ordered pipeline stages a job goes through, and the job folder they share.

Job folder (``<data_dir>/jobs/<id>``)::

    capture/           the capture folder (images/, rig.json, capture.json) + stage.json
    reconstruct/ ...   one folder per stage, each with its stage.json (pipeline.stage)
    overrides.json     operator's archetype / parameter overrides (read by the model stage)
    report.json        the job's report (DESIGN.md), written when the last stage finished

A stage is a function ``stage(job_dir: Path, settings) -> None`` that writes
``job_dir/<name>/`` and its ``stage.json`` (atomically: `pipeline.stage.open_stage`). A stage
is finished when its folder holds a complete ``stage.json``; a job resumes at the first
stage that is not. ``STAGES`` below is the one list to extend when a stage is added.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from pipeline.errors import PipelineError

StageFn = Callable[[Path, Any], None]

#: Packages whose errors are the station's own: their message is the reason, no traceback.
OWN_PACKAGES = ("pipeline", "catalog", "station", "sim", "drivers")


@dataclass(frozen=True)
class Stage:
    """One step of a job: its folder name, the job state while it runs, and its function."""

    name: str
    state: str
    run: StageFn
    remodel: bool = False    # re-run from here when the operator overrides archetype/parameters


class StageFailure(PipelineError):
    """A stage failed on this product with an error that is not one of the pipeline's own (a
    fault in a library, say): its type and message, and the stage, as the job's reason."""

    def __init__(self, stage: str, message: str, record: dict[str, Any]):
        super().__init__(message)
        self.stage = stage
        self.record = record


def stage_failure(stage: str, exc: BaseException) -> StageFailure:
    """The report's ``error`` record of stage ``stage`` failing with ``exc``, as a StageFailure:
    ``{"stage", "type", "message"}`` and, for an error that is not the pipeline's own, the
    innermost frames of its traceback (for the developers; never shown as the reason)."""
    import traceback

    own = exc.__class__.__module__.split(".")[0] in OWN_PACKAGES
    message = str(exc) or type(exc).__name__
    if not own:
        message = f"{type(exc).__name__}: {message}"
    record: dict[str, Any] = {"stage": stage, "type": type(exc).__name__, "message": message}
    if not own:
        record["traceback"] = traceback.format_exception(type(exc), exc, exc.__traceback__, limit=-6)
    return StageFailure(stage, f"{stage}: {message}", record)


def finished(job_dir: Path, name: str) -> bool:
    """Whether ``job_dir/name`` holds a complete ``stage.json`` of that stage."""
    p = Path(job_dir) / name / "stage.json"
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("stage") == name and "timings_s" in doc


def first_unfinished(job_dir: Path, stages: list[Stage]) -> str | None:
    """The name of the first stage of ``stages`` not finished in ``job_dir`` (None: all are)."""
    for st in stages:
        if not finished(job_dir, st.name):
            return st.name
    return None


def stage_options(settings: Any, name: str) -> dict[str, Any]:
    return dict((getattr(settings, "pipeline", None) or {}).get(name, {}))


def _config(cls, settings: Any, name: str):
    opts = stage_options(settings, name)
    try:
        return cls(**opts)
    except TypeError as exc:
        from station.errors import SettingsError

        raise SettingsError(f"[pipeline.{name}]: {exc}; the options are {sorted(cls.field_help())}") from None


# ---------------------------------------------------------------------- pipeline stages
def capture_stage(job_dir: Path, settings: Any) -> None:
    """Takes the capture on the rig (see `station.rig`); run by the capture worker."""
    from station.rig import capture_job

    capture_job(job_dir, settings)


def reconstruct_stage(job_dir: Path, settings: Any) -> None:
    from pipeline.reconstruct import ReconstructConfig, reconstruct

    reconstruct(job_dir / "capture", job_dir, _config(ReconstructConfig, settings, "reconstruct"))


def views_stage(job_dir: Path, settings: Any) -> None:
    from pipeline.views import ViewsConfig, make_views

    make_views(job_dir, _config(ViewsConfig, settings, "views"), capture_dir=job_dir / "capture")


def classify_stage(job_dir: Path, settings: Any) -> None:
    from pipeline.classify import ClassifyConfig, classify

    classify(job_dir, _config(ClassifyConfig, settings, "classify"))


def overrides(job_dir: Path) -> dict[str, Any]:
    """The operator's overrides of the job (``overrides.json``: archetype, parameters)."""
    return _read(Path(job_dir) / "overrides.json")


def skip_stage(job_dir: Path, name: str, reason: str, **results: Any) -> None:
    """Finish stage ``name`` without outputs (e.g. a product that is not catalogable)."""
    from pipeline.stage import open_stage

    with open_stage(job_dir, name, inputs={}, config=None) as st:
        st.results.update({"skipped": reason, **results})
        st.warn(f"skipped: {reason}")


def _results(job_dir: Path, name: str) -> dict[str, Any]:
    return _read(Path(job_dir) / name / "stage.json").get("results") or {}


def measure_stage(job_dir: Path, settings: Any) -> None:
    """Measures the classified archetype (or the operator's, from ``overrides.json``)."""
    from pipeline.measure import MeasureConfig, measure_views

    given = overrides(job_dir).get("archetype")
    cls = _results(job_dir, "classify")
    code = given or cls.get("archetype")
    if not code:
        skip_stage(job_dir, "measure", "the product is not catalogable", catalogable=False)
        return
    candidates = None
    if not given:
        # The classifier's candidates are measured too and the best fit is kept: on views
        # reconstructed through the rig its first choice is often a near miss.
        candidates = [c for c in _read(Path(job_dir) / "classify" / "classification.json").get("candidates") or []
                      if c.get("archetype")]
    measure_views(job_dir, code, _config(MeasureConfig, settings, "measure"), candidates=candidates)


def model_stage(job_dir: Path, settings: Any) -> None:
    """Builds the model from the measurements, with the operator's parameters where given."""
    import shutil

    from pipeline.model import ModelConfig, build_model
    from pipeline.stage import write_json

    if _results(job_dir, "measure").get("skipped"):
        skip_stage(job_dir, "model", "nothing was measured")
        return
    cfg = _config(ModelConfig, settings, "model")
    params = overrides(job_dir).get("parameters") or {}
    if not params:
        build_model(job_dir, cfg)
        return
    # the builder reads job/measure/measurements.json: give it the overridden parameters in a
    # shadow job folder, then move the model folder it writes into place
    shadow = job_dir / ".override"
    shutil.rmtree(shadow, ignore_errors=True)
    (shadow / "measure").mkdir(parents=True)
    try:
        doc = _read(job_dir / "measure" / "measurements.json")
        doc["parameters"] = {**doc.get("parameters", {}), **{k: float(v) for k, v in params.items()}}
        doc.pop("profile", None)          # a revolved profile would ignore the parameters
        doc["overridden"] = sorted(params)
        write_json(shadow / "measure" / "measurements.json", doc)
        shutil.copy(job_dir / "measure" / "stage.json", shadow / "measure" / "stage.json")
        if (job_dir / "views").is_dir():
            (shadow / "views").symlink_to((job_dir / "views").resolve(), target_is_directory=True)
        build_model(shadow, cfg)
        shutil.rmtree(job_dir / "model", ignore_errors=True)
        (shadow / "model").rename(job_dir / "model")
    finally:
        shutil.rmtree(shadow, ignore_errors=True)


def validate_stage(job_dir: Path, settings: Any) -> None:
    """Compares the model with the ground truth where the capture has one (simulated rig)."""
    from pipeline.validate import ValidateConfig, validate

    ref = job_dir / "capture" / "truth" / "mesh.ply"
    if not ref.is_file():
        skip_stage(job_dir, "validate", "the capture has no ground truth")
        return
    if not (job_dir / "model" / "model.stl").is_file():
        skip_stage(job_dir, "validate", "no model was built")
        return
    validate(job_dir, ref, _config(ValidateConfig, settings, "validate"))


#: The stages of every job, in order: the one list to extend when a stage is added.
#: ``remodel``: the stages re-run when the operator overrides the archetype (from the first
#: of them) or only the parameters (from the last).
STAGES: list[Stage] = [
    Stage("capture", "capturing", capture_stage),
    Stage("reconstruct", "reconstructing", reconstruct_stage),
    Stage("views", "reconstructing", views_stage),
    Stage("classify", "classifying", classify_stage),
    Stage("measure", "measuring", measure_stage, remodel=True),
    Stage("model", "modeling", model_stage, remodel=True),
    Stage("validate", "modeling", validate_stage),
]


def load_stages(spec: str) -> list[Stage]:
    """The stage list named by ``module:attribute`` (the ``stages`` setting)."""
    import importlib

    from station.errors import SettingsError

    mod, _, attr = spec.partition(":")
    try:
        stages = getattr(importlib.import_module(mod), attr or "STAGES")
    except (ImportError, AttributeError) as exc:
        raise SettingsError(f"stages {spec!r}: cannot load it ({exc}); expected module:attribute") from None
    stages = list(stages)
    if not stages or stages[0].name != "capture":
        raise SettingsError(f"stages {spec!r}: the first stage must be 'capture'")
    return stages


# ---------------------------------------------------------------------- report
def _read(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
        return doc if isinstance(doc, dict) else {}
    except (OSError, ValueError):
        return {}


def measured_overlays(job_dir: Path) -> dict[str, list[dict[str, Any]]]:
    """The measured dimensions drawn on the orthographic views, in view pixels.

    From ``measure/measurements.json`` (parameter, view, value, height ``z_mm`` above the
    product's base) and ``views/views.json`` (each view's ``origin_mm``, ``right``,
    ``mm_per_px``) with the base taken from the view's silhouette: the height as a vertical
    line on the product axis, each width or depth at its height as a horizontal line centred
    on the axis. Returns view name -> list of ``{"type": "line", x0, y0, x1, y1, label}``.
    """
    import cv2
    import numpy as np

    job_dir = Path(job_dir)
    meas = _read(job_dir / "measure" / "measurements.json")
    views = (_read(job_dir / "views" / "views.json").get("views") or {})
    out: dict[str, list[dict[str, Any]]] = {}
    base: dict[str, float | None] = {}
    for m in meas.get("measurements") or []:
        name = m.get("view") or ""
        v = views.get(name)
        if not v or m.get("unit") != "mm" or not isinstance(m.get("value"), (int, float)):
            continue
        if name not in base:
            sil = cv2.imread(str(job_dir / "views" / v.get("silhouette", f"silhouette_{name}.png")), cv2.IMREAD_GRAYSCALE)
            rows = np.nonzero(sil.any(axis=1))[0] if sil is not None else []
            base[name] = float(rows[-1]) if len(rows) else None
        if base[name] is None:
            continue
        px = float(v["mm_per_px"])
        axis = float(-np.asarray(v["origin_mm"], float) @ np.asarray(v["right"], float)) / px   # column of x = y = 0
        val = float(m["value"])
        if m["name"] == "height":
            line = (axis, base[name], axis, base[name] - val / px)
        elif m.get("z_mm") is not None:
            row = base[name] - float(m["z_mm"]) / px
            line = (axis - val / px / 2, row, axis + val / px / 2, row)
        else:
            continue
        x0, y0, x1, y1 = (round(c, 1) for c in line)
        out.setdefault(name, []).append({"type": "line", "x0": x0, "y0": y0, "x1": x1, "y1": y1,
                                         "label": f"{m['name']} {val:.1f}"})
    return out


def compose_report(job_dir: Path, stages: list[Stage], job: dict[str, Any] | None = None,
                   error: dict[str, Any] | None = None) -> dict[str, Any]:
    """``report.json`` of a job whose stages have finished, or of one where a stage failed:
    ``error`` (``{"stage", "type", "message"}``) is then the report's ``error``, the job needs
    review with that stage as its reason, and ``failed_stage`` names it.

    A stage that writes ``report.json`` itself wins; otherwise the report gathers the
    ``results`` of every stage's ``stage.json`` (keys ``catalogable``, ``archetype``,
    ``rotational``, ``confidence``, ``candidates``, ``parameters``, ``pose_in_rig``, ``mesh``,
    ``outputs``), the timings and the warnings.
    """
    job_dir = Path(job_dir)
    report: dict[str, Any] = {"catalogable": None, "archetype": None, "rotational": None, "confidence": {},
                              "candidates": [], "parameters": {}, "pose_in_rig": None, "outputs": {},
                              "mesh": None, "timings_s": {}, "warnings": [], "stages": {},
                              "needs_review": False, "review_reasons": []}
    total = 0.0
    for st in stages:
        doc = _read(job_dir / st.name / "stage.json")
        if not doc:
            continue
        res = doc.get("results") or {}
        for key in ("catalogable", "archetype", "rotational", "pose_in_rig", "mesh"):
            if res.get(key) is not None:
                report[key] = res[key]
        for key in ("confidence", "parameters"):
            if isinstance(res.get(key), dict):
                report[key].update(res[key])
            elif isinstance(res.get(key), (int, float)):
                report[key][st.name] = res[key]
        if res.get("candidates"):
            report["candidates"] = res["candidates"]
        if res.get("needs_review"):
            report["needs_review"] = True
            report["review_reasons"].append(st.name)
        for key, rel in (doc.get("outputs") or {}).items():
            if isinstance(rel, str) and key in ("step", "glb", "obj", "stl"):
                report["outputs"][key] = f"{st.name}/{rel}"
        t = float((doc.get("timings_s") or {}).get("total", 0.0))
        report["timings_s"][st.name] = t
        total += t
        report["warnings"] += [f"{st.name}: {w}" for w in doc.get("warnings") or []]
        report["stages"][st.name] = {"results": res, "outputs": doc.get("outputs") or {}}
    cls = _read(job_dir / "classify" / "classification.json")
    if cls.get("candidates"):
        report["candidates"] = cls["candidates"]
    val = _read(job_dir / "validate" / "validation.json")
    if val:
        report["validation"] = {k: v for k, v in val.items() if isinstance(v, (int, float, str))}
    if (job_dir / "views" / "views.json").is_file():
        report["outputs"]["views"] = "views"
        report["overlays"] = measured_overlays(job_dir)
    report["timings_s"]["total"] = round(total, 4)
    own = _read(job_dir / "report.json")
    if own and own.get("written_by") != "station":
        return own
    if error is not None:
        report["error"] = error
        report["failed_stage"] = error.get("stage")
        report["needs_review"] = True
        if error.get("stage") not in report["review_reasons"]:
            report["review_reasons"].append(error.get("stage"))
    report["written_by"] = "station"
    report["written_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    if job:
        report["job"] = {k: job.get(k) for k in ("id", "sku", "name", "source")}
    return report
