"""The calibrated review decision (`pipeline.measure.review`) and its use by the measure stage."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.measure import review as R


def good_entry(**kw):
    e = {"archetype": "040301", "p": 0.95, "profile_rms_mm": 0.1, "top_rms_mm": 0.15, "shape_out_of_range": 0,
         "size_out_of_range": 0, "shows_features": True}
    return {**e, **kw}


def sizes(unc):
    return [{"name": "height", "unit": "mm", "uncertainty": unc}, {"name": "squareness", "unit": "1", "uncertainty": 9.0}]


def test_features_of_a_product():
    fits = [good_entry(archetype="040401", p=0.6, profile_rms_mm=0.12, top_rms_mm=0.3),
            {"archetype": "050101", "p": 0.05, "skipped": "not measured"},
            good_entry(p=0.3, top_rms_mm=None)]
    x = R.features(fits, 2, 0.5, {"catalogable": 1.0, "first_level": 0.9, "second_level": 0.2}, sizes(1.9))
    f = dict(zip(R.FEATURES, x))
    assert f["log_choice_p"] == pytest.approx(np.log(0.5)) and f["log_p"] == pytest.approx(np.log(0.3))
    assert f["log_first_level"] == pytest.approx(np.log(0.9)) and f["log_second_level"] == pytest.approx(np.log(0.2))
    assert f["not_first"] == 1.0 and f["hides_features"] == 0.0
    assert f["log_profile_rms"] == pytest.approx(np.log(0.1 + 0.03))
    assert f["log_top_rms"] == pytest.approx(np.log(0.03))           # no top outline compared
    assert f["profile_gap"] == pytest.approx(np.log(0.15 / 0.13))     # the other measured one, 0.02 mm worse
    assert f["top_gap"] == pytest.approx(np.log(0.33 / 0.03))
    assert f["close_alternatives"] == 1.0                               # within 0.05 mm; the skipped one does not count
    assert f["log_uncertainty"] == pytest.approx(np.log(2.0))         # the unitless one does not count
    assert f["family_04"] == 1.0 and sum(f[f"family_{k}"] for k in R.FAMILIES) == 1.0
    # one candidate: the choice is sure and nothing else fits; no confidences given: none is doubted
    y = dict(zip(R.FEATURES, R.features([good_entry(shows_features=False)], 0, None, None, [])))
    assert y["log_choice_p"] == 0.0 and y["log_first_level"] == 0.0 and y["hides_features"] == 1.0
    assert y["profile_gap"] == R.NO_ALTERNATIVE_GAP and y["close_alternatives"] == 0.0 and y["not_first"] == 0.0


def synthetic(n, rng):
    """Products whose model is wrong where the choice is unsure or the fit poor."""
    X, y = [], []
    for _ in range(n):
        cp = rng.uniform(0.05, 1.0)
        rms = rng.lognormal(np.log(0.15), 0.6)
        wrong = rng.random() < 1 / (1 + np.exp(-(-2.0 - 3.0 * np.log(cp) + 2.0 * np.log(rms / 0.15))))
        fits = [good_entry(profile_rms_mm=rms), good_entry(archetype="040401", profile_rms_mm=rms + rng.uniform(0, 0.5))]
        X.append(R.features(fits, 0, cp, {"first_level": rng.uniform(0.5, 1.0)}, sizes(rng.uniform(0.05, 1.0))))
        y.append(float(wrong))
    return np.stack(X), np.array(y)


def test_fit_review_ranks_the_wrong_models_first_and_sets_its_threshold_out_of_fold():
    rng = np.random.default_rng(0)
    X, y = synthetic(400, rng)
    model, fig = R.fit_review(X, y, recall=0.8)
    assert fig["converged"] and fig["products"] == 400 and fig["wrong"] == int(y.sum())
    assert fig["wrong_sent_out_of_fold"] >= 0.8 * y.sum()
    w = dict(zip(R.FEATURES, model.weights))
    assert w["log_choice_p"] < 0 < w["log_profile_rms"]
    # on fresh products of the same kind: about the recall asked for, from well under all products
    Xt, yt = synthetic(400, rng)
    p = np.array([model.probability(x) for x in Xt])
    sent = p >= model.threshold
    assert (sent & (yt > 0)).sum() / yt.sum() > 0.7
    assert sent.mean() < 0.8 * (fig["sent_out_of_fold"] / 400) + 0.2
    assert sent.mean() < 0.75
    # an unsure choice with a poor fit reads so in words
    bad = R.features([good_entry(profile_rms_mm=1.5)], 0, 0.1, {"first_level": 0.9}, sizes(0.2))
    assert model.probability(bad) > model.threshold
    assert "the choice among the candidate archetypes is unsure" in model.reasons(bad)
    with pytest.raises(ValueError, match="both right and wrong"):
        R.fit_review(X, np.zeros(len(X)))


def test_the_shipped_review_model_loads_and_separates_a_sure_product_from_a_doubtful_one():
    model = R.load_review()
    assert model is not None and 0 < model.threshold < 1
    cal = model.record["calibration"]
    assert cal["products"] >= 200 and cal["wrong"] > 10 and cal["data_seeds"]
    assert cal["wrong_sent_out_of_fold"] >= cal["recall"] * cal["wrong"]
    assert "measure_rig.py" in model.record["command"] and "--fit-review" in model.record["command"]
    sure_fits = [good_entry(p=0.97), good_entry(archetype="040401", p=0.02, profile_rms_mm=1.2, top_rms_mm=0.9)]
    sure = R.features(sure_fits, 0, 0.99, {"catalogable": 1.0, "first_level": 0.99, "second_level": 0.99}, sizes(0.1))
    doubt_fits = [good_entry(archetype="050301", p=0.5, profile_rms_mm=0.95),
                  good_entry(p=0.4, profile_rms_mm=0.9, shape_out_of_range=2)]
    doubtful = R.features(doubt_fits, 1, 0.3, {"catalogable": 1.0, "first_level": 0.6, "second_level": 0.9}, sizes(4.0))
    assert model.probability(sure) < model.threshold <= model.probability(doubtful)


def test_load_review_names_a_bad_file(tmp_path):
    assert R.load_review(tmp_path / "none.json") is None
    bad = tmp_path / "review.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="review.json: not a review model"):
        R.load_review(bad)
    doc = {"features": list(R.FEATURES), "bias": 0.0, "weights": [0.0] * len(R.FEATURES),
           "mean": [0.0] * len(R.FEATURES), "scale": [1.0] * len(R.FEATURES), "threshold": 1.5}
    bad.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="threshold in"):
        R.load_review(bad)
    bad.write_text(json.dumps({**doc, "threshold": 0.5, "scale": [0.0] * len(R.FEATURES)}))
    with pytest.raises(ValueError, match="scale above 0"):
        R.load_review(bad)


def test_the_measure_stage_reviews_by_the_calibrated_model(job_factory, tmp_path):
    """Measured among candidates, a product goes to review by the calibrated probability; the
    rules' reasons stay as notes (and warnings where it is not sent); 'rules' restores them."""
    from pipeline.measure import MeasureConfig, measure_views

    job, _, _ = job_factory("040301", seed=3)
    cands = [{"archetype": "040301", "p": 0.9}, {"archetype": "040401", "p": 0.1}]
    conf = {"catalogable": 1.0, "first_level": 0.9, "second_level": 0.99}

    def model_file(bias, thr):
        doc = {"features": list(R.FEATURES), "bias": bias, "weights": [0.0] * len(R.FEATURES),
               "mean": [0.0] * len(R.FEATURES), "scale": [1.0] * len(R.FEATURES), "threshold": thr}
        path = tmp_path / f"review{bias}.json"
        path.write_text(json.dumps(doc))
        return str(path)

    # strict rules: the fit's residual is over the bar
    strict = dict(workers=1, max_rms_mm=0.001)
    doc = measure_views(job, "040301", MeasureConfig(review="rules", **strict), candidates=cands, confidence=conf)
    assert doc["needs_review"] and any("does not fit" in r for r in doc["review_reasons"])
    # a model sure the product is right (p = 0.05 under 0.5): not sent, the rule's reason a warning
    doc = measure_views(job, "040301", MeasureConfig(review_file=model_file(-2.944, 0.5), **strict),
                        candidates=cands, confidence=conf)
    assert not doc["needs_review"] and doc["review_reasons"] == [] and doc["review_p"] == pytest.approx(0.05, abs=1e-3)
    assert any("does not fit" in n for n in doc["rule_notes"])
    assert any("not sent to review" in w and "does not fit" in w for w in doc["warnings"])
    stage = json.loads((job / "measure" / "stage.json").read_text())
    assert stage["results"]["review_p"] == pytest.approx(0.05, abs=1e-3) and not stage["results"]["needs_review"]
    # a model that doubts it (p = 0.95): sent, its probability first in the reasons
    doc = measure_views(job, "040301", MeasureConfig(review_file=model_file(2.944, 0.5), workers=1),
                        candidates=cands, confidence=conf)
    assert doc["needs_review"] and doc["review_reasons"][0].startswith("the model is likely wrong (calibrated probability 0.95")
    # review_p overrides the model's threshold
    doc = measure_views(job, "040301", MeasureConfig(review_file=model_file(2.944, 0.5), review_p=0.99, workers=1),
                        candidates=cands, confidence=conf)
    assert not doc["needs_review"]
    # a missing model is an error that names it, not a silent fallback
    from pipeline.measure.errors import MeasureError

    with pytest.raises(MeasureError, match="none.json is missing"):
        measure_views(job, "040301", MeasureConfig(review_file=str(tmp_path / "none.json"), workers=1),
                      candidates=cands, confidence=conf)


def test_a_product_no_candidate_fits_is_not_catalogable_and_gets_no_model(job_factory):
    """Measured among candidates, a product whose best archetype misses its silhouettes by more
    than no_fit_mm is not catalogable: measurements kept, no model, the report names the
    closest archetype and the job goes to review."""
    from pipeline.measure import MeasureConfig, measure_views
    from pipeline.stage import write_json
    from station.stages import STAGES, PipelineOptions, compose_report, model_stage

    job, _, _ = job_factory("040301", seed=3)
    cands = [{"archetype": "040301", "p": 0.9}, {"archetype": "040401", "p": 0.1}]
    doc = measure_views(job, "040301", MeasureConfig(workers=1), candidates=cands)
    assert doc.get("catalogable") is not False                     # it fits well under 5 mm
    doc = measure_views(job, "040301", MeasureConfig(workers=1, no_fit_mm=0.01), candidates=cands)
    assert doc["catalogable"] is False and doc["needs_review"]
    assert doc["review_reasons"][0].startswith("no archetype of the catalog fits the product: the best, 040301")
    st = json.loads((job / "measure" / "stage.json").read_text())["results"]
    assert st["catalogable"] is False and st["archetype"] is None and st["closest_archetype"] == "040301"
    assert (job / "measure" / "measurements.json").is_file()
    (job / "classify").mkdir(exist_ok=True)
    write_json(job / "classify" / "stage.json", {"stage": "classify", "results": {"catalogable": True, "archetype": "040301"}})
    model_stage(job, PipelineOptions())
    assert json.loads((job / "model" / "stage.json").read_text())["results"]["skipped"].startswith("no archetype")
    assert not (job / "model" / "model.stl").exists()
    rep = compose_report(job, STAGES[1:])
    assert rep["catalogable"] is False and rep["archetype"] is None and rep["closest_archetype"] == "040301"
    assert rep["needs_review"] and any(n["stage"] == "measure" and "no archetype" in n["text"] for n in rep["review_notes"])
    # one given archetype (an operator's) is always modelled
    doc = measure_views(job, "040301", MeasureConfig(workers=1, no_fit_mm=0.01))
    assert doc.get("catalogable") is not False


def test_a_missing_or_malformed_fitted_model_is_a_measure_error_naming_it(job_factory, tmp_path):
    from pipeline.measure import MeasureConfig, measure_views
    from pipeline.measure.errors import MeasureError, ModelFileError

    job, _, _ = job_factory("040301", seed=3)
    cands = [{"archetype": "040301", "p": 0.9}, {"archetype": "040401", "p": 0.1}]
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2")
    for cfg, name in ((MeasureConfig(workers=1, choice_file=str(tmp_path / "gone.json")), "gone.json is missing"),
                      (MeasureConfig(workers=1, choice_file=str(bad)), "bad.json: not a candidate-choice model"),
                      (MeasureConfig(workers=1, review_file=str(bad)), "bad.json: not a review model")):
        with pytest.raises(ModelFileError, match=name) as err:
            measure_views(job, "040301", cfg, candidates=cands)
        assert isinstance(err.value, MeasureError)
    # the hand-set weights need no file
    measure_views(job, "040301", MeasureConfig(workers=1, choice="weighted", choice_file=str(tmp_path / "gone.json")),
                  candidates=cands)
