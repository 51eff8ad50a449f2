"""The candidate choice: its features, its calibration, its rules, and the pruned measurement."""
from __future__ import annotations

import json

import numpy as np
import pytest

import catalog
from pipeline.measure import MeasureConfig, candidate_order, choose_candidate, measure_candidates, measure_candidates_pruned
from pipeline.measure import choice as C
from pipeline.measure.silhouette import load_views


def entry(code, p, prof, top, measured=None, shows=None):
    arch = catalog.get(code)
    return {"archetype": code, "p": p, "profile_rms_mm": prof, "top_rms_mm": top, "rms_mm": float(np.hypot(prof, top or 0)),
            "parameters": len(arch.params), "measured": measured or arch.defaults(), "shows_features": shows}


def test_out_of_range_counts_shape_parameters_apart_from_sizes():
    pouch = {**catalog.get("010101").defaults(), "seal_thickness": 7.6, "width": 400.0}
    assert C.out_of_range("010101", pouch) == (1, 1)      # the seal is no pouch's; the width is a size
    assert C.out_of_range("010101", catalog.get("010101").defaults()) == (0, 0)
    assert C.out_of_range("010101", {"width": 100.0}) == (len(catalog.get("010101").params), 0)


def test_features_of_a_candidate_set():
    fits = [entry("050301", 0.9, 0.11, 0.26), entry("050302", 0.05, 0.13, None), {"archetype": "050303", "error": "cut off"}]
    x = C.features(fits)
    assert x[2] is None
    f = dict(zip(C.FEATURES, x[0]))
    assert f["first"] == 1 and np.isclose(f["log_p"], np.log(0.9)) and np.isclose(f["profile_rms"], 0.11)
    assert np.isclose(f["log_profile_rms"], np.log(0.11 + C.LOG_FLOOR_MM))
    g = dict(zip(C.FEATURES, x[1]))
    assert g["first"] == 0 and np.isclose(g["top_rms"], 0.26)   # no top residual: the worst of the others'
    assert np.isclose(g["complexity"], len(catalog.get("050302").params) / 10)


def _synthetic_sets(rng, n):
    """Candidate sets where the truth fits best on hull-like residuals and the classifier is
    right 80% of the time."""
    codes = ["040101", "040201", "050101", "020101", "030101"]
    out = []
    for _ in range(n):
        truth = codes[rng.integers(len(codes))]
        order = list(rng.permutation(codes))
        if rng.uniform() < 0.8:
            order.remove(truth)
            order.insert(0, truth)
        ps = np.sort(rng.dirichlet(np.ones(len(codes))))[::-1]
        fits = [entry(c, float(p), float(rng.uniform(0.05, 0.3) if c == truth else rng.uniform(0.2, 3.0)),
                      float(rng.uniform(0.05, 0.5))) for c, p in zip(order, ps)]
        out.append((fits, truth))
    return out


def test_fit_choice_learns_to_trust_the_fit_and_generalises():
    rng = np.random.default_rng(0)
    w, fig = C.fit_choice(_synthetic_sets(rng, 150))
    assert fig["converged"] and fig["products"] == 150
    wd = dict(zip(C.FEATURES, w))
    assert wd["log_profile_rms"] + wd["profile_rms"] < 0       # a worse profile fit scores lower
    model = C.ChoiceModel(w)
    held = _synthetic_sets(np.random.default_rng(1), 100)
    right = sum(fits[int(np.argmax([s if s is not None else -np.inf for s in model.scores(fits)]))]["archetype"] == t
                for fits, t in held)
    first = sum(fits[0]["archetype"] == t for fits, t in held)
    assert right >= 95 and right > first
    p = model.probabilities(held[0][0])
    assert np.isclose(sum(p), 1.0)
    with pytest.raises(ValueError, match="true archetype"):
        C.fit_choice([([entry("040101", 1.0, 0.1, 0.1)], "040101")])


def test_the_shipped_choice_model_loads_and_names_its_calibration():
    model = C.load_choice()
    assert model is not None, "pipeline/measure/choice.json is missing"
    rec = model.record["calibration"]
    assert rec["products"] >= 50 and rec["data_seed"] not in (1, 2, 3, 4, 5)
    assert "measure_rig.py" in model.record["command"]
    w = dict(zip(C.FEATURES, model.weights))
    assert w["log_p"] > 0                                   # the classifier's odds count
    assert w["log_profile_rms"] + w["profile_rms"] < 0      # and so does the fit


def test_load_choice_names_a_bad_file(tmp_path):
    assert C.load_choice(tmp_path / "none.json") is None
    bad = tmp_path / "choice.json"
    bad.write_text("{")
    with pytest.raises(ValueError, match="choice.json"):
        C.load_choice(bad)
    bad.write_text(json.dumps({"features": ["log_p"], "weights": [1.0]}))
    with pytest.raises(ValueError, match="expected the features"):
        C.load_choice(bad)


@pytest.mark.parametrize("how", ["calibrated", "weighted"])
def test_a_candidate_out_of_its_ranges_loses_to_one_that_fits(how):
    """A five-profile bottle whose stations are out of range fits a pouch's hull better than the
    pouch does; the pouch fits within its ranges and under max_rms_mm, so it is kept."""
    bottle = catalog.get("050301").defaults()
    bottle_bad = {**bottle, "z_1": -40.0, "z_2": -20.0}
    fits = [entry("010101", 0.3, 0.55, 0.2), entry("050301", 0.7, 0.05, 0.1, bottle_bad)]
    assert C.out_of_range("050301", bottle_bad)[0] > 0
    cfg = MeasureConfig(choice=how)
    assert choose_candidate(fits, cfg) == 0
    # no candidate fits within its ranges: the score decides again
    fits[0]["profile_rms_mm"] = 2.0
    assert choose_candidate(fits, cfg) == 1


def test_occam_keeps_the_simpler_archetype_only_where_the_top_fits_as_well():
    """050102 (one profile) fits the front and side of a five-profile curved bottle as well as
    050302, but not its top outline: the five-profile bottle stays."""
    cfg = MeasureConfig(choice="weighted")
    fits = [entry("050302", 0.56, 0.028, 0.28), entry("050102", 0.42, 0.028, 1.52)]
    assert choose_candidate(fits, cfg) == 0
    fits[1]["top_rms_mm"] = 0.29   # the top fits as well too: the simpler one
    assert choose_candidate(fits, cfg) == 1
    assert candidate_order(fits, cfg)[0] == 1 and sorted(candidate_order(fits, cfg)) == [0, 1]


def test_pruned_measurement_chooses_as_measuring_every_candidate(job_factory, tmp_path):
    """The candidates a perfect fit could not make the choice are not measured, and the choice
    is the one measuring all of them gives."""
    job, _, _ = job_factory("040301", seed=3)
    views = load_views(job / "views")
    codes = ["040301", "050101", "040401", "020101", "030101", "010101"]
    probs = {"040301": 0.93, "050101": 0.04, "040401": 0.02, "020101": 0.005, "030101": 0.003, "010101": 0.002}
    w = np.zeros(len(C.FEATURES))
    wd = dict(zip(C.FEATURES, range(len(C.FEATURES))))
    w[wd["log_p"]], w[wd["log_profile_rms"]], w[wd["shape_out_of_range"]] = 1.0, -1.5, -1.0
    path = tmp_path / "choice.json"
    path.write_text(json.dumps({"features": list(C.FEATURES), "weights": list(w)}))
    cfg = MeasureConfig(workers=1, choice_file=str(path))
    docs, fits = measure_candidates_pruned(views, codes, probs, cfg)
    _, every = measure_candidates(views, codes, probs, cfg)
    skipped = [f for f in fits if "skipped" in f]
    assert {f["archetype"] for f in skipped} >= {"020101", "030101", "010101"}
    assert all("best possible score" in f["skipped"] for f in skipped)
    assert candidate_order(fits, cfg)[0] == candidate_order(every, cfg)[0] == 0
    assert all(docs[i] is None for i, f in enumerate(fits) if "skipped" in f)
    # without the calibrated model every candidate is measured
    _, fits2 = measure_candidates_pruned(views, codes, probs, MeasureConfig(workers=1, choice="weighted", choice_file=str(path)))
    assert not any("skipped" in f for f in fits2)


def test_choice_probability_is_the_softmax_over_the_measured_candidates(tmp_path):
    from pipeline.measure import choice_probability

    w = np.zeros(len(C.FEATURES))
    w[C.FEATURES.index("log_p")], w[C.FEATURES.index("log_profile_rms")] = 1.0, -1.5
    path = tmp_path / "choice.json"
    path.write_text(json.dumps({"features": list(C.FEATURES), "weights": list(w)}))
    cfg = MeasureConfig(choice_file=str(path))
    fits = [entry("040301", 0.6, 0.05, 0.1), entry("040401", 0.4, 0.05, 0.1)]
    p0 = choice_probability(fits, 0, cfg)
    assert np.isclose(p0, 0.6) and np.isclose(p0 + choice_probability(fits, 1, cfg), 1.0)
    fits.append({"archetype": "050101", "p": 0.01, "skipped": "not measured", "upper_bound": 0.0})
    assert np.isclose(choice_probability(fits, 0, cfg), p0)
    fits.append(entry("050101", 0.4, 0.05, 0.1))
    assert np.isclose(choice_probability(fits, 0, cfg), 0.6 / 1.4)
    assert choice_probability(fits, 0, MeasureConfig(choice="weighted")) is None


def test_the_choice_reason_matches_the_numbers():
    """The words of the choice's warning agree with its residuals: a candidate with the larger
    residual is never said to fit better."""
    from pipeline.measure import MeasureConfig, choice_reason

    cfg = MeasureConfig()
    worse = [{"archetype": "050303", "rms_mm": 0.242, "parameters": 20, "shape_out_of_range": 0},
             {"archetype": "040503", "rms_mm": 0.272, "parameters": 16, "shape_out_of_range": 0}]
    why = choice_reason(worse, 1, cfg)
    assert "better" not in why and "0.272 against 0.242" in why
    better = [dict(worse[0], rms_mm=0.45), dict(worse[1], rms_mm=0.12)]
    assert choice_reason(better, 1, cfg).startswith("it fits the silhouettes better than the classifier's 050303")
    nested = [{"archetype": "040301", "rms_mm": 0.20, "parameters": 5, "shape_out_of_range": 0},
              {"archetype": "040101", "rms_mm": 0.21, "parameters": 3, "shape_out_of_range": 0}]
    assert choice_reason(nested, 1, cfg).startswith("it has fewer parameters")
    ranged = [dict(worse[0], shape_out_of_range=3), worse[1]]
    assert "3 shape parameter(s) outside their ranges" in choice_reason(ranged, 1, cfg)
