"""The job's ``report.json`` (docs/architecture.md), composed from its stages' ``stage.json``
and files when the last stage finished or a stage failed (`compose_report`): what the stages
found, the candidate archetypes and why the chosen one (`_candidates`), what the model was
built from, why the job needs review (`_review_notes`), and the measured dimensions drawn on
the views (`measured_overlays`). Re-exported by `station.stages`.
"""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import catalog
from station.overrides import overrides
from station.stage_core import Stage, read_doc

#: The grey model's files a report lists under ``outputs`` (the model stage's output keys).
MODEL_OUTPUTS = ("step", "glb", "obj", "stl")
#: The textured model's files (the texture stage's output keys, docs/texture.md "Exports"):
#: texture.png, model_textured.glb, model.obj / .mtl / .png, model.usdz, the subdivision cage.
TEXTURE_OUTPUTS = ("texture", "textured_glb", "textured_obj", "mtl", "textured_png", "usdz",
                   "cage_usd", "cage_obj")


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
    meas = read_doc(job_dir / "measure" / "measurements.json")
    views = (read_doc(job_dir / "views" / "views.json").get("views") or {})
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


def _archetype_name(code: str | None) -> str | None:
    """The catalog's name of archetype ``code`` ("not catalogable" for None; None for a code it
    does not know)."""
    if not code:
        return "not catalogable" if code is None else None
    try:
        return catalog.get(code).name
    except Exception:  # noqa: BLE001 - a code the catalog does not know has no name
        return None


def _choice_probabilities(fits: list[dict[str, Any]], config: dict[str, Any] | None) -> list[float | None]:
    """Each measured candidate's calibrated choice probability (`pipeline.measure.choice_probability`,
    under the measure stage's recorded config); None where there is none (the hand-weighted
    choice, a measure stage that recorded no config)."""
    if not config:
        return [None] * len(fits)
    try:
        # the measure stage's module (OpenCV, SciPy: seconds) only for a report that has fits
        from pipeline.measure import MeasureConfig, choice_probability

        names = {f.name for f in dataclasses.fields(MeasureConfig)}
        cfg = MeasureConfig(**{k: v for k, v in (config or {}).items() if k in names})
        out = []
        for i, f in enumerate(fits):
            pk = choice_probability(fits, i, cfg) if "rms_mm" in f and not f.get("error") else None
            out.append(None if pk is None else round(float(pk), 4))
        return out
    except Exception:  # noqa: BLE001 - the probabilities are an aid, never a reason to lose the report
        return [None] * len(fits)


def _candidates(report: dict[str, Any], classified: list[dict[str, Any]], measure: dict[str, Any],
                ov: dict[str, Any]) -> tuple[list[dict[str, Any]], dict[str, Any] | None]:
    """The candidate archetypes (the classifier's and those the measurement fitted), each with its
    catalog name, classifier probability ``p``, fit residual ``rms_mm`` (mm RMS), calibrated
    ``choice_p`` and ``chosen``; and the choice: ``{"archetype", "name", "by", "reason"}``."""
    res, cfg = measure.get("results") or {}, measure.get("config") or {}
    fits = [f for f in res.get("candidates") or [] if isinstance(f, dict)]
    chosen = report.get("archetype")
    rows: dict[Any, dict[str, Any]] = {}
    for c in classified:
        if not isinstance(c, dict):
            continue
        code = c.get("archetype", c.get("code"))
        p = c.get("p", c.get("score"))
        rows.setdefault(code, {"archetype": code, "name": _archetype_name(code), "p": p, "rms_mm": None,
                               "choice_p": None, "classifier_rank": len(rows) + 1})
    for f, cp in zip(fits, _choice_probabilities(fits, cfg)):
        code = f.get("archetype")
        row = rows.setdefault(code, {"archetype": code, "name": _archetype_name(code), "p": f.get("p"),
                                     "rms_mm": None, "choice_p": None, "classifier_rank": None})
        row.update({"rms_mm": f.get("rms_mm"), "profile_rms_mm": f.get("profile_rms_mm"),
                    "top_rms_mm": f.get("top_rms_mm"), "out_of_range": f.get("out_of_range"), "choice_p": cp})
        for k in ("skipped", "error"):
            if f.get(k):
                row[k] = f[k]
    if chosen and not fits and isinstance(res.get("rms_mm"), (int, float)) and chosen == res.get("archetype"):
        rows.setdefault(chosen, {"archetype": chosen, "name": _archetype_name(chosen), "p": None,
                                 "choice_p": None, "classifier_rank": None})["rms_mm"] = res["rms_mm"]
    if chosen and chosen not in rows:
        rows[chosen] = {"archetype": chosen, "name": _archetype_name(chosen), "p": None, "rms_mm": None,
                        "choice_p": None, "classifier_rank": None}
    if chosen and isinstance(res.get("choice_p"), (int, float)) and res.get("chosen") == chosen:
        rows[chosen]["choice_p"] = res["choice_p"]      # what the measure stage decided with
    out = list(rows.values())
    for r in out:
        r["chosen"] = bool(chosen) and r["archetype"] == chosen
    if not chosen:
        return out, None
    first = next((r for r in out if r.get("classifier_rank") == 1), None)
    row = rows[chosen]

    def mm(r: dict[str, Any] | None) -> str:
        v = (r or {}).get("rms_mm")
        return f"{v:.3f} mm RMS" if isinstance(v, (int, float)) else "not measurable"

    model_code = ((report.get("stages") or {}).get("model") or {}).get("results", {}).get("archetype")
    if ov.get("archetype") == chosen:
        by, reason = "operator", "set by the operator"
    elif res.get("archetype") and model_code and model_code == chosen and res["archetype"] != chosen:
        by, reason = "model", (f"the measured archetype {res['archetype']} could not be built: the model was built "
                               f"as the next candidate")
    elif first is not None and first["archetype"] != chosen and fits:
        by = "measurement"
        reason = (res.get("choice_reason") if res.get("chosen") == chosen and res.get("choice_reason") else
                  f"kept by the measurement over the classifier's first choice {first['archetype']} "
                  f"({mm(row)} against {mm(first)})")
    elif first is not None and first["archetype"] == chosen:
        by = "classifier"
        reason = "the classifier's first choice" + (f", confirmed by the fit ({mm(row)})" if len(fits) > 1 else "")
    else:
        by, reason = "measurement", "the archetype the measurement kept"
    if isinstance(row.get("choice_p"), (int, float)):
        reason += f"; calibrated choice probability {row['choice_p']:.2f}"
    return out, {"archetype": chosen, "name": row.get("name"), "by": by, "reason": reason}


def _review_notes(job_dir: Path, stages: list[Stage], report: dict[str, Any]) -> list[dict[str, str]]:
    """Why the job needs review, in plain words: ``[{"stage", "text"}]`` from the stages that
    flag it (their warnings), a product that is not catalogable and the error."""
    notes: list[dict[str, str]] = []
    for st in stages:
        doc = read_doc(job_dir / st.name / "stage.json")
        res = doc.get("results") or {}
        if not res.get("needs_review"):
            continue
        warnings = [w for w in doc.get("warnings") or [] if isinstance(w, str)]
        conf = res.get("confidence")
        if st.name == "classify" and isinstance(conf, dict) and conf:
            thr = (doc.get("config") or {}).get("threshold")
            text = "the classifier is not sure of the product's archetype: confidence " + ", ".join(
                f"{k} {float(v):.2f}" for k, v in conf.items() if isinstance(v, (int, float)))
            notes.append({"stage": st.name, "text": text + (f" (it needs {thr:g})" if isinstance(thr, (int, float)) else "")})
            warnings = [w for w in warnings if not w.startswith("confidence below")]
        notes += [{"stage": st.name, "text": w} for w in warnings]
        if not warnings and st.name != "classify":
            notes.append({"stage": st.name, "text": f"the {st.name} stage asks for a review"})
    if report.get("catalogable") is False and not report.get("closest_archetype"):
        notes.append({"stage": "classify", "text": "the product is not catalogable: no archetype of the catalog "
                                                   "fits it, so no model was built"})
    return notes


def _new_report() -> dict[str, Any]:
    """A station report before the stages fill it in."""
    return {"catalogable": None, "archetype": None, "rotational": None, "confidence": {},
            "candidates": [], "parameters": {}, "pose_in_rig": None, "outputs": {},
            "mesh": None, "timings_s": {}, "warnings": [], "stages": {},
            "needs_review": False, "review_reasons": []}


def _gather_stages(job_dir: Path, stages: list[Stage],
                   report: dict[str, Any]) -> tuple[float, list[dict[str, Any]], dict[str, Any]]:
    """Add to ``report`` what each stage with a ``stage.json`` found: its results, its model files
    that exist, its time, warnings and review. Returns the stages' total time, the classifier's
    candidates and the measure stage's ``stage.json``."""
    total = 0.0
    classified: list[dict[str, Any]] = []
    measure_doc: dict[str, Any] = {}
    for st in stages:
        doc = read_doc(job_dir / st.name / "stage.json")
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
        if st.name == "measure":
            measure_doc = doc
        elif res.get("candidates"):
            classified = res["candidates"]
        if res.get("needs_review"):
            report["needs_review"] = True
            report["review_reasons"].append(st.name)
        for key, rel in (doc.get("outputs") or {}).items():
            if isinstance(rel, str) and key in MODEL_OUTPUTS + TEXTURE_OUTPUTS and (job_dir / st.name / rel).is_file():
                report["outputs"][key] = f"{st.name}/{rel}"
        t = float((doc.get("timings_s") or {}).get("total", 0.0))
        report["timings_s"][st.name] = t
        total += t
        report["warnings"] += [f"{st.name}: {w}" for w in doc.get("warnings") or []]
        report["stages"][st.name] = {"results": res, "outputs": doc.get("outputs") or {}}
    return total, classified, measure_doc


def _name_closest(report: dict[str, Any]) -> None:
    """A product the measure stage found that no archetype fits: none is the product's, the
    closest is named (``closest_archetype``)."""
    if report["catalogable"] is False:
        closest = ((report["stages"].get("measure") or {}).get("results") or {}).get("closest_archetype")
        report["archetype"] = None
        if closest:
            report["closest_archetype"] = closest


def _operator_parameters(report: dict[str, Any], ov: dict[str, Any], measured: dict[str, Any]) -> dict[str, Any]:
    """The operator's parameters the model was built with: those the model stage recorded
    (``operator_parameters``), or, where it does not say, the overrides it can take (for the
    archetype the report names, parameters that were measured, finite numbers)."""
    model_res = ((report["stages"].get("model") or {}).get("results") or {})
    applied = model_res.get("operator_parameters")
    if not isinstance(applied, dict):   # a model stage that does not say: the overrides it can take
        given = ov.get("parameters") if isinstance(ov.get("parameters"), dict) else {}
        same = not ov.get("archetype") or ov.get("archetype") == report["archetype"]
        applied = {k: v for k, v in given.items() if same and (not measured or k in measured)
                   and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)}
    return applied


def _set_parameters(job_dir: Path, report: dict[str, Any], ov: dict[str, Any]) -> None:
    """What the model was built from: the measured values (those of the candidate the model
    stage fell back to, where it did), the operator's where given, and those the model builder
    brought into the catalog's ranges (``model/model.json``): the report's ``parameters``,
    ``parameter_sources``, ``measured_parameters`` and ``model_from``."""
    measured = dict(report["parameters"])
    applied = _operator_parameters(report, ov, measured)
    params = {**measured, **applied}
    sources = {k: "operator" if k in applied else "measured" for k in params}
    built = read_doc(job_dir / "model" / "model.json")
    built_params = built.get("parameters") if isinstance(built.get("parameters"), dict) else {}
    if built:
        report["model_from"] = "profile" if "profile_points" in built_params else "parameters"
    if report.get("model_from") == "parameters" and built.get("archetype") == report["archetype"]:
        for k, v in built_params.items():
            if k in params and isinstance(v, (int, float)) and isinstance(params[k], (int, float)) \
                    and abs(float(v) - float(params[k])) > 1e-6 * max(1.0, abs(float(v))):
                params[k], sources[k] = v, "adjusted"
    report["parameters"] = params
    report["parameter_sources"] = sources
    report["measured_parameters"] = measured


def _overrides_record(ov: dict[str, Any]) -> dict[str, Any] | None:
    """The report's ``overrides``: the operator's archetype, parameters and when they were given
    (None: none given)."""
    record = {k: ov[k] for k in ("archetype", "parameters", "updated_utc") if k in ov} or None
    if record and isinstance(record.get("parameters"), dict):
        # as they are, but standard JSON: a value that is not a finite number is shown as text
        record["parameters"] = {k: v if not isinstance(v, float) or math.isfinite(v) else str(v)
                                for k, v in record["parameters"].items()}
    return record


def _add_error(report: dict[str, Any], error: dict[str, Any]) -> None:
    """The failure of a stage in the report: its ``error``, ``failed_stage``, and the job needs
    review with that stage as its reason."""
    report["error"] = error
    report["failed_stage"] = error.get("stage")
    report["needs_review"] = True
    if error.get("stage") not in report["review_reasons"]:
        report["review_reasons"].append(error.get("stage"))
    report["review_notes"].append({"stage": str(error.get("stage")),
                                   "text": f"the {error.get('stage')} stage failed: {error.get('message')}"})


def compose_report(job_dir: Path, stages: list[Stage], job: dict[str, Any] | None = None,
                   error: dict[str, Any] | None = None) -> dict[str, Any]:
    """``report.json`` of a job whose stages have finished, or of one where a stage failed:
    ``error`` (``{"stage", "type", "message"}``) is then the report's ``error``, the job needs
    review with that stage as its reason, and ``failed_stage`` names it.

    A stage that writes ``report.json`` itself wins; otherwise the report gathers the
    ``results`` of every stage's ``stage.json`` (keys ``catalogable``, ``archetype``,
    ``rotational``, ``confidence``, ``candidates``, ``parameters``, ``pose_in_rig``, ``mesh``,
    ``outputs``: the model files and the textured ones, `MODEL_OUTPUTS` and `TEXTURE_OUTPUTS`,
    only files that exist), the timings and the warnings, and says:

    - ``parameters``: what the model was built from (`_set_parameters`), ``parameter_sources``
      where each value came from (``measured``; ``operator``, from ``overrides.json``;
      ``adjusted``, brought into the catalog's ranges by the model builder),
      ``measured_parameters`` what was measured and ``overrides`` the operator's overrides;
    - ``candidates``: the archetypes considered (`_candidates`: name, classifier probability,
      fit residual, calibrated choice probability, ``chosen``) and ``choice``: why the chosen one;
    - ``review_notes``: why the job needs review, in plain words (`_review_notes`).
    """
    job_dir = Path(job_dir)
    report = _new_report()
    total, classified, measure_doc = _gather_stages(job_dir, stages, report)
    _name_closest(report)
    cls = read_doc(job_dir / "classify" / "classification.json")
    if cls.get("candidates"):
        classified = cls["candidates"]
    ov = overrides(job_dir)
    _set_parameters(job_dir, report, ov)
    report["overrides"] = _overrides_record(ov)
    report["candidates"], report["choice"] = _candidates(report, classified, measure_doc, ov)
    val = read_doc(job_dir / "validate" / "validation.json")
    if val:
        report["validation"] = {k: v for k, v in val.items() if isinstance(v, (int, float, str))}
    if (job_dir / "views" / "views.json").is_file():
        report["outputs"]["views"] = "views"
        report["overlays"] = measured_overlays(job_dir)
    report["timings_s"]["total"] = round(total, 4)
    own = read_doc(job_dir / "report.json")
    if own and own.get("written_by") != "station":
        return own
    report["review_notes"] = _review_notes(job_dir, stages, report)
    if error is not None:
        _add_error(report, error)
    report["written_by"] = "station"
    report["written_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    if job:
        report["job"] = {k: job.get(k) for k in ("id", "sku", "name", "source")}
    return report
