"""The measure stage on a job folder: `measure_views` reads ``views/``, measures the archetype
and the classifier's candidates, keeps one, decides the review and writes ``measure/``:
``measurements.json`` (the chosen archetype's measurements), ``candidates.json`` (the other
measured candidates, best first: the model stage's fallbacks) and ``stage.json`` (every
candidate's fit entry, the choice and its probability; the package's docstring says what each
holds)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline.measure.candidate import measure_candidate
from pipeline.measure.choose import candidate_order, choice_probability, choice_reason
from pipeline.measure.config import MeasureConfig
from pipeline.measure.errors import MeasureError, ModelFileError
from pipeline.measure.pool import measure_candidates_pruned
from pipeline.measure.review import REVIEW_PATH, calibrated_review, load_review
from pipeline.measure.silhouette import load_views
from pipeline.stage import open_stage, write_json


STAGE = "measure"


def measure_views(job_dir: Path, code: str, config: MeasureConfig | None = None,
                  rotational: bool | None = None, candidates: list[dict[str, Any]] | None = None,
                  confidence: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run the measurement stage on ``job_dir/views`` for archetype ``code``; writes
    ``job_dir/measure/measurements.json`` and ``stage.json``. ``rotational`` None decides from
    the top view. ``candidates`` (the classifier's ``{"archetype", "p"}`` list) are measured
    too when ``verify_candidates`` is on, and the best fitting one is kept
    (`choose_candidate`); the comparison is in ``results["candidates"]``, and with ``review``
    'calibrated' the review is decided by the calibrated model over the choice, the fit and the
    classifier's ``confidence`` (its per-stage confidences). Returns the measurements document."""
    cfg = config or MeasureConfig()
    job_dir = Path(job_dir)
    views_dir = job_dir / "views"
    codes, probs = _candidate_codes(code, candidates, cfg)
    with open_stage(job_dir, STAGE, inputs={"views": str(views_dir), "archetype": code, "rotational": rotational,
                                            "candidates": codes if len(codes) > 1 else None},
                    config=cfg) as st:
        views = load_views(views_dir)
        with st.timed("measure"):
            if len(codes) == 1:
                d, f = measure_candidate(views, code, probs.get(code, 0.0), cfg, rotational)
                docs, fits = [d], [f]
            else:
                docs, fits = measure_candidates_pruned(views, codes, probs, cfg, rotational, st.warn)
            if all(d is None for d in docs):
                raise MeasureError("none of the candidate archetypes could be measured: "
                                   + "; ".join(f"{f['archetype']}: {f.get('error') or f.get('skipped')}" for f in fits))
            order = candidate_order(fits, cfg)
            k = order[0] if order else 0
            doc = docs[k]
        if len(codes) > 1:
            code = _decide(doc, fits, k, code, confidence, cfg, st)
        _write(st, doc, docs, order, len(codes) > 1)
        st.results.update({"archetype": code, "rotational": doc["rotational"], "parameters": doc["parameters"],
                           "needs_review": doc["needs_review"], "rms_mm": doc["refinement"]["rms_mm"]})
        if doc.get("catalogable") is False:
            st.results.update(catalogable=False, archetype=None, closest_archetype=code,
                              not_catalogable=doc["not_catalogable"])
        for r in doc["review_reasons"]:
            st.warn(r)
        for w in doc["warnings"]:
            st.warn(w)
    return doc


def _candidate_codes(code: str, candidates, cfg: MeasureConfig) -> tuple[list[str], dict[str, float]]:
    """(the archetypes to measure, the classifier's first; their probabilities)."""
    codes = [code]
    probs = {code: 1.0}
    if candidates and cfg.verify_candidates:
        for c in candidates:
            if c.get("archetype") and c["archetype"] not in codes:
                codes.append(c["archetype"])
        probs = {c["archetype"]: float(c.get("p", 0.0)) for c in candidates if c.get("archetype")}
        probs.setdefault(code, 1.0)
    return codes, probs


def _decide(doc, fits, k, code, confidence, cfg: MeasureConfig, st) -> str:
    """The choice of candidate ``k`` recorded, the review decided over it, and a product no
    archetype fits called not catalogable; returns the chosen code."""
    st.results["candidates"] = fits
    st.results["chosen"] = fits[k]["archetype"]
    pk = choice_probability(fits, k, cfg)
    if pk is not None:
        st.results["choice_p"] = round(pk, 4)
    reviewer = load_review(cfg.review_file) if cfg.review == "calibrated" else None
    if cfg.review == "calibrated" and reviewer is None:
        raise ModelFileError(f"the calibrated review's model {cfg.review_file or REVIEW_PATH} is missing "
                             "(set review = 'rules' to review by the rules alone)")
    if reviewer is not None:
        calibrated_review(doc, fits, k, pk, confidence, reviewer, cfg, st)
    elif pk is not None and pk < cfg.review_choice_p:
        doc["needs_review"] = True
        doc["review_reasons"].append(
            f"the choice of {fits[k]['archetype']} among the candidates is unsure (calibrated probability "
            f"{pk:.2f}, expected at least {cfg.review_choice_p:g})")
    if k != 0:
        why = choice_reason(fits, k, cfg)
        st.results["choice_reason"] = why
        st.warn(f"archetype {fits[k]['archetype']} was kept instead of the classifier's {code}: {why}")
    code = fits[k]["archetype"]
    worst = max(float(fits[k].get("profile_rms_mm") or 0.0), float(fits[k].get("top_rms_mm") or 0.0))
    if cfg.no_fit_mm and worst > cfg.no_fit_mm:
        why = (f"no archetype of the catalog fits the product: the best, {code}, misses its silhouettes by "
               f"{worst:.1f} mm RMS (at most {cfg.no_fit_mm:g} mm for a catalogable product)")
        doc.update(catalogable=False, not_catalogable=why, needs_review=True)
        doc["review_reasons"].insert(0, why)
    return code


def _write(st, doc, docs, order, several: bool) -> None:
    """measurements.json, and with several candidates candidates.json: the other measured
    candidates, best first (the model stage's fallbacks when the chosen one cannot be built)."""
    doc.pop("_profiles", None)
    write_json(st.dir / "measurements.json", doc)
    st.outputs["measurements"] = "measurements.json"
    if several:
        others = [docs[i] for i in order[1:] if docs[i] is not None]
        for d in others:
            d.pop("_profiles", None)
        write_json(st.dir / "candidates.json", others)
        st.outputs["candidates"] = "candidates.json"
