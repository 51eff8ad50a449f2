"""Jobs made by hand for the review tests: finished capture, reconstruct, views and classify
folders written directly, a quick stand-in for the measure stage that reports given values
(with the measure stage's records, warnings and candidate fits), and the real model and
validate stages (``pipeline.model`` without STEP: a few milliseconds).

    job = make_job(station, measured={"height": 400.0, ...}, classified=[("040101", 0.6), ...])

`make_job` runs the stages from measure on with a worker, as the station does, and returns
the finished job.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.errors import StageInputError
from pipeline.stage import open_stage, write_json
from station.stages import Stage, capture_stage, model_stage, overrides, skip_stage, validate_stage

PLAN = "measure-plan.json"        # what the stand-in measure stage reports (in the job folder)
MM_PER_PX = 0.5


def _made_by_hand(name: str):
    def run(job_dir: Path, settings) -> None:
        raise StageInputError(f"the {name} stage of {job_dir} was made by hand and cannot run again")
    return run


def measure(job_dir: Path, settings) -> None:
    """'measure': the plan's values for its archetype (the archetype's defaults for another one
    the operator names), with the measure stage's records, range checks and candidate fits."""
    import catalog

    job_dir = Path(job_dir)
    if (job_dir / "fail-measure").exists():
        raise StageInputError(f"{job_dir / 'views' / 'views.json'} is missing: the views stage of {job_dir} wrote none")
    plan = json.loads((job_dir / PLAN).read_text())
    given = overrides(job_dir).get("archetype")
    code = given or plan.get("archetype")
    if not code:
        skip_stage(job_dir, "measure", "the product is not catalogable", catalogable=False)
        return
    arch = catalog.get(code)
    params = dict(plan["parameters"]) if code == plan.get("archetype") else arch.defaults()
    records, reasons = [], []
    for p in arch.params:
        v = params[p.name]
        rec = {"name": p.name, "value": v, "unit": p.unit, "view": plan.get("views", {}).get(p.name, p.view.value),
               "min": p.min, "max": p.max, "in_range": p.min <= v <= p.max}
        if p.name in plan.get("z_mm", {}):
            rec["z_mm"] = plan["z_mm"][p.name]
        if not rec["in_range"]:
            rec["violation"] = f"{p.name} = {v:.3f} {p.unit} is out of its range [{p.min:g}, {p.max:g}] {p.unit}"
            reasons.append(rec["violation"])
        records.append(rec)
    fits = plan.get("fits") if not given else None
    with open_stage(job_dir, "measure", {"archetype": code}, None) as st:
        if fits:
            st.results.update({"candidates": fits, "chosen": code})
            if plan.get("choice_p") is not None:
                st.results["choice_p"] = plan["choice_p"]
                if plan["choice_p"] < 0.8:
                    reasons.append(f"the choice of {code} among the candidates is unsure (calibrated probability "
                                   f"{plan['choice_p']:.2f}, expected at least 0.8)")
            first = fits[0]
            if first["archetype"] != code:
                mine = next(f for f in fits if f["archetype"] == code)
                why = (f"it fits the silhouettes better than the classifier's {first['archetype']} "
                       f"({mine['rms_mm']:.3f} against {first['rms_mm']:.3f} mm RMS)")
                st.results["choice_reason"] = why          # as pipeline.measure.choice_reason words it
                st.warn(f"archetype {code} was kept instead of the classifier's {first['archetype']}: {why}")
        doc = {"archetype": code, "name": arch.name, "family": arch.family, "rotational": False, "units": "mm",
               "parameters": params, "measurements": records, "refinement": {"rms_mm": plan.get("rms_mm", 0.2)},
               "silhouette": {"centre_offset_mm": [0.0, 0.0]}, "needs_review": bool(reasons),
               "review_reasons": reasons, "warnings": []}
        write_json(st.dir / "measurements.json", doc)
        st.outputs["measurements"] = "measurements.json"
        st.results.update({"archetype": code, "rotational": False, "parameters": params,
                           "needs_review": bool(reasons), "rms_mm": doc["refinement"]["rms_mm"]})
        for r in reasons:
            st.warn(r)


STAGES = [
    Stage("capture", "capturing", capture_stage),
    Stage("reconstruct", "reconstructing", _made_by_hand("reconstruct")),
    Stage("views", "reconstructing", _made_by_hand("views")),
    Stage("classify", "classifying", _made_by_hand("classify")),
    Stage("measure", "measuring", measure, remodel=True),
    Stage("model", "modeling", model_stage, remodel=True),
    Stage("validate", "modeling", validate_stage),
]
SPEC = "tests.station.reviewstages:STAGES"


def review_settings(tmp_path, product_mesh, **kw):
    from tests.station.conftest import make_settings

    return make_settings(tmp_path, product_mesh, stages=SPEC, pipeline={"model": {"step": False}}, **kw)


def write_views(folder: Path, views: dict[str, tuple[int, int, tuple[int, int, int, int]]]) -> None:
    """Views folder: per view name (width, height, silhouette box (x0, y0, x1, y1) inclusive), a
    colour image and a silhouette of that size, and views.json (0.5 mm per pixel, the product
    axis on the box's centre column, the base on its last row)."""
    with open_stage(folder, "views", {}, None) as st:
        doc = {}
        for name, (w, h, (x0, y0, x1, y1)) in views.items():
            sil = np.zeros((h, w), np.uint8)
            sil[y0:y1 + 1, x0:x1 + 1] = 255
            color = np.full((h, w, 3), 40, np.uint8)
            color[sil > 0] = (200, 210, 225)
            cv2.imwrite(str(st.dir / f"silhouette_{name}.png"), sil)
            cv2.imwrite(str(st.dir / f"color_{name}.png"), color)
            axis_px = (x0 + x1 + 1) / 2
            doc[name] = {"origin_mm": [-axis_px * MM_PER_PX, 0.0, 0.0], "right": [1, 0, 0], "down": [0, 0, -1],
                         "mm_per_px": MM_PER_PX, "silhouette": f"silhouette_{name}.png"}
        write_json(st.dir / "views.json", {"views": doc})
        st.outputs["views"] = "views.json"


def make_job(station, *, sku: str = "REV-0001", source: str = "rig", archetype: str | None = "040101",
             measured: dict[str, float] | None = None, classified: list[tuple[str | None, float]] | None = None,
             confidence: dict[str, float] | None = None, fits: list[dict[str, Any]] | None = None,
             choice_p: float | None = None, views: dict | None = None, plan: dict[str, Any] | None = None,
             run: bool = True) -> dict:
    """A job whose capture, reconstruct, views and classify folders are written here and whose
    measure (the stand-in), model and validate stages run as on the station. ``archetype``
    None: not catalogable. Returns the job (the API's detail) once finished."""
    import catalog

    store, settings = station.store, station.settings
    job = store.create_job(sku, "", source, "measure", str(settings.jobs_dir.resolve()))
    folder = Path(job.folder)
    folder.mkdir(parents=True)
    write_json(folder / "job.json", {"id": job.id, "sku": sku, "name": "", "source": source})
    for name in ("capture", "reconstruct"):
        with open_stage(folder, name, {}, None) as st:
            st.results["made_by"] = "test"
    if views:
        write_views(folder, views)
    else:
        with open_stage(folder, "views", {}, None):
            pass
    classified = classified or [(archetype, 0.9)]
    confidence = confidence or {"family": 0.95, "archetype": 0.9}
    with open_stage(folder, "classify", {}, None) as st:
        cands = [{"archetype": c, "catalogable": c is not None, "p": p} for c, p in classified]
        write_json(st.dir / "classification.json", {"catalogable": classified[0][0] is not None,
                                                    "archetype": classified[0][0], "confidence": confidence,
                                                    "candidates": cands})
        low = min(confidence.values()) < 0.8
        if low:
            st.warn(f"confidence below 0.8 ({confidence}): needs review; candidates "
                    + ", ".join(f"{c or 'not catalogable'} ({p:.2f})" for c, p in classified))
        st.results.update({"catalogable": classified[0][0] is not None, "archetype": classified[0][0],
                           "rotational": False, "confidence": confidence, "needs_review": low})
        st.config["threshold"] = 0.8
    params = measured or (catalog.get(archetype).defaults() if archetype else {})
    write_json(folder / PLAN, {"archetype": archetype, "parameters": params, "fits": fits, "choice_p": choice_p,
                               **(plan or {})})
    if run:
        return run_queued(station, job.id)
    return station.client.get(f"/api/v1/jobs/{job.id}").json()


def run_queued(station, job_id: int) -> dict:
    """Run a job the API queued again (an override, a re-run) to its end, here."""
    from station.worker import Worker

    assert station.store.get(job_id).state == "queued"
    assert Worker(station.settings, station.store, "process").run_once(), "no job was waiting"
    return station.client.get(f"/api/v1/jobs/{job_id}").json()
