"""Measurement, modeling and validation on synthetic ground truth."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

import catalog
from pipeline.measure import CutOffError, EmptyViewError, UnmeasurableError, measure, measure_views
from pipeline.measure.outlines import half_size_at, make_shape, outline_polylines
from pipeline.measure.silhouette import load_views, vertical_profile
from pipeline.measure.synthetic import write_views
from pipeline.model import model_from_measurements
from pipeline.validate import deviation

# A few products per macro family: (code, seed of the random parameters; None = defaults).
CASES = [
    ("010101", None), ("010102", 4),
    ("020101", 1), ("020102", 2), ("020103", 3), ("020104", None),
    ("030101", None), ("030102", 5),
    ("040102", 6), ("040303", 7), ("040501", 8),
    ("050101", 9), ("050204", None),
]


def _errors(doc, truth):
    return np.array([abs(doc["parameters"][k] - v) for k, v in truth.items()
                     if catalog.get(doc["archetype"]).schema[k].unit == "mm"])


def test_half_profile_is_subpixel(job_factory):
    job, p, _ = job_factory("020101", {"width": 83.37, "depth": 41.13, "height": 60.07})
    v = load_views(job / "views")
    F = vertical_profile(v["front"])
    S = vertical_profile(v["right"])
    assert abs(np.median(F.half) - 83.37 / 2) < 0.1
    assert abs(np.median(S.half) - 41.13 / 2) < 0.1
    assert abs(F.height - 60.07) < 0.2
    assert abs(np.median(F.centre)) < 0.1


def test_model_silhouette_from_shape_matches_rendering(job_factory):
    job, p, _ = job_factory("050202")
    v = load_views(job / "views")
    F = vertical_profile(v["front"], median_px=1)
    fp, sp, closed = outline_polylines(make_shape(catalog.get("050202"), p))
    model = half_size_at(fp, F.z - F.z_bottom, closed)
    assert np.median(np.abs(model - F.half)) < 0.1


@pytest.mark.parametrize("code,seed", CASES)
def test_measures_known_products(job_factory, code, seed):
    job, truth, mesh = job_factory(code, seed=seed)
    doc = measure(load_views(job / "views"), code)
    e = _errors(doc, truth)
    assert np.median(e) < 0.3, doc["parameters"]
    assert e.max() < 1.0, {k: (doc["parameters"][k], truth[k]) for k in truth}
    assert doc["refinement"]["rms_mm"] < 0.2
    # a value within its error of a range bound may be reported out of range; nothing else
    assert not [r for r in doc["review_reasons"] if "out of its range" not in r], doc["review_reasons"]
    model = model_from_measurements(doc)[0].mesh
    _, st = deviation(mesh, model)
    assert st["median_mm"] < 0.3 and st["mean_mm"] < 0.5, st
    # every parameter is traced to a view and a feature
    for rec in doc["measurements"]:
        assert rec["view"] in ("front", "right", "top", "front_right") and rec["feature"]
        assert rec["uncertainty"] is not None and rec["uncertainty"] < 2.0


def test_section_shape_from_diagonal_view_or_top_view(job_factory):
    job, truth, _ = job_factory("040101", {**catalog.get("040101").defaults(), "squareness": 4.2})
    doc = measure(load_views(job / "views"), "040101")
    assert abs(doc["parameters"]["squareness"] - 4.2) < 0.1
    assert next(r for r in doc["measurements"] if r["name"] == "squareness")["view"] == "front_right"
    # views written without the diagonal one: the top outline measures it
    doc = measure(load_views(job / "views", optional=()), "040101")
    assert abs(doc["parameters"]["squareness"] - 4.2) < 0.15
    assert next(r for r in doc["measurements"] if r["name"] == "squareness")["view"] == "top"


def test_curved_bottle_squareness_from_diagonal_view(job_factory):
    # a curved bottle squarer than an ellipse (a squeeze bottle, say)
    a = catalog.get("050302")
    job, truth, mesh = job_factory("050302", {**a.defaults(), "squareness": 3.0})
    doc = measure(load_views(job / "views"), "050302")
    assert abs(doc["parameters"]["squareness"] - 3.0) < 0.1
    _, st = deviation(mesh, model_from_measurements(doc)[0].mesh)
    assert st["median_mm"] < 0.3 and st["mean_mm"] < 0.5, st


def test_rotational_product_is_revolved_from_its_profile(job_factory):
    job, truth, mesh = job_factory("050103", rotational=True, seed=11)
    doc = measure(load_views(job / "views"), "050103")
    assert doc["rotational"]
    prof = np.asarray(doc["profile"])
    assert prof[0, 1] == 0.0 and abs(prof[-1, 1] - truth["height"]) < 0.3 and len(prof) <= 40
    model = catalog.revolve(prof).mesh
    _, st = deviation(mesh, model)
    assert st["median_mm"] < 0.3 and st["mean_mm"] < 0.5, st
    for k in range(3):
        assert doc["parameters"][f"depth_{k}"] == doc["parameters"][f"width_{k}"]


def test_non_round_product_is_not_rotational(job_factory):
    job, _, _ = job_factory("050101")
    assert not measure(load_views(job / "views"), "050101")["rotational"]


# ------------------------------------------------------------------ bad input

def test_empty_views_raise(job_factory):
    job, _, _ = job_factory("020101")
    for name in ("front", "right", "top", "front_right"):
        cv2.imwrite(str(job / "views" / f"silhouette_{name}.png"), np.zeros((200, 300), np.uint8))
    doc = json.loads((job / "views" / "views.json").read_text())
    for e in doc["views"].values():
        e["width"], e["height"] = 300, 200
    (job / "views" / "views.json").write_text(json.dumps(doc))
    with pytest.raises(EmptyViewError, match="front.*empty"):
        measure(load_views(job / "views"), "020101")


def test_product_cut_off_by_the_border_raises(tmp_path):
    box = trimesh.creation.box((60, 30, 80))
    box.apply_translation([0, 0, 40])
    write_views(box, tmp_path / "views", margin_mm=0.0)
    with pytest.raises(CutOffError, match="border of the 'front' view"):
        measure(load_views(tmp_path / "views"), "020101")


def test_unknown_code_and_missing_views(job_factory):
    job, _, _ = job_factory("020101")
    with pytest.raises(UnmeasurableError, match="unknown archetype code '029999'"):
        measure(load_views(job / "views"), "029999")
    with pytest.raises(UnmeasurableError, match="'right' view is missing"):
        measure({"front": load_views(job / "views")["front"]}, "020101")


def test_wrong_archetype_needs_review(job_factory):
    job, _, _ = job_factory("050204")  # a curved bottle with a cone, measured as a sharp box
    doc = measure(load_views(job / "views"), "020101")
    assert doc["needs_review"]
    assert any("does not fit the silhouettes" in r for r in doc["review_reasons"])


def test_out_of_range_is_reported_not_clamped(tmp_path):
    box = trimesh.creation.box((400, 100, 150))  # wider than a catalog box may be (320 mm)
    box.apply_translation([0, 0, 75])
    write_views(box, tmp_path / "views")
    doc = measure(load_views(tmp_path / "views"), "020101")
    assert abs(doc["parameters"]["width"] - 400) < 0.3
    rec = next(r for r in doc["measurements"] if r["name"] == "width")
    assert not rec["in_range"] and "out of its range" in rec["violation"]
    assert doc["needs_review"]


# ------------------------------------------------------------------ stages

def test_stages_write_their_outputs(job_factory):
    from pipeline.model import ModelConfig, build_model
    from pipeline.validate import ValidateConfig, validate

    job, truth, mesh = job_factory("040202", seed=12)
    mesh.export(job / "reference.ply")
    doc = measure_views(job, "040202")
    assert (job / "measure" / "measurements.json").is_file() and (job / "measure" / "stage.json").is_file()
    out = build_model(job, ModelConfig(step=True))
    for f in ("model.step", "model.glb", "model.stl", "model.obj", "params.json", "model.json", "stage.json"):
        assert (job / "model" / f).is_file(), f
    assert np.allclose(out["pose_in_rig"], np.eye(4), atol=0.2)
    assert out["mesh"]["triangles"] < 5000 and out["mesh"]["bytes"] < 300_000
    for n, lod in out["lods"].items():
        assert lod["triangles"] <= int(n) and (job / "model" / lod["path"]).is_file()
    assert "v " in (job / "model" / "model.obj").read_text()[:2000]
    v = validate(job, job / "reference.ply", ValidateConfig(reference_frame="product"))
    assert v["median_mm"] < 0.3 and v["mean_mm"] < 0.5
    for f in ("validation.json", "deviation.png", "overlay.png", "stage.json"):
        assert (job / "validate" / f).is_file(), f
    st = json.loads((job / "validate" / "stage.json").read_text())
    assert st["results"]["p95_mm"] >= st["results"]["median_mm"]


def test_every_archetype_default_glb_is_light(tmp_path):
    from pipeline.model import lod_meshes, write_glb

    for a in catalog.archetypes():
        for rot in ([False, True] if a.can_rotate else [False]):
            m = a.build(None, rotational=rot).mesh
            n = write_glb(m, tmp_path / "m.glb")
            assert len(m.faces) < 5000 and n < 300_000, (a.code, rot, len(m.faces), n)
    lods = lod_meshes(catalog.build("050302").mesh, (2000, 500))
    assert len(lods[2000].faces) <= 2000 and len(lods[500].faces) <= 500
    assert lods[500].is_watertight


def test_top_view_missing_needs_review_with_the_reason(job_factory):
    job, truth, _ = job_factory("040101", {**catalog.get("040101").defaults(), "squareness": 3.6})
    v = load_views(job / "views")
    doc = measure({k: v[k] for k in ("front", "right")}, "040101")
    assert doc["needs_review"]
    assert any("squareness is measured on the top view, which is missing" in r for r in doc["review_reasons"])
    # the front and side parameters are still measured
    assert abs(doc["parameters"]["height"] - truth["height"]) < 0.3


def test_out_of_range_measurement_keeps_its_size_and_other_parameters_their_nearest_valid_value(tmp_path):
    box = trimesh.creation.box((400, 100, 150))
    box.apply_translation([0, 0, 75])
    write_views(box, tmp_path / "views")
    doc = measure(load_views(tmp_path / "views"), "020101")
    assert any("width = 400" in r and "out of its range" in r for r in doc["review_reasons"])
    model, notes = model_from_measurements(doc)
    # a product larger than the catalog foresees is modelled at its size, and said to be
    assert any(n.startswith("width = 400") and "outside its catalog range [20, 320] mm: built as measured" in n
               for n in notes), notes
    assert abs(model.mesh.extents[0] - doc["parameters"]["width"]) < 1e-6 and model.mesh.is_watertight
    # a shape parameter (no length) out of its range is brought to the nearest valid value
    arch = catalog.get("040101")
    sq = next(p for p in arch.params if p.name == "squareness")
    params = {**arch.defaults(), "squareness": sq.max * 3, "height": 400.0}
    model, notes = model_from_measurements({"archetype": "040101", "parameters": params})
    assert any(n.startswith("squareness") and f"built with {sq.max:.3f}" in n for n in notes), notes
    assert any(n.startswith("height = 400") and "built as measured" in n for n in notes), notes
    assert abs(model.mesh.extents[2] - 400) < 1e-6


def _can(rim: bool) -> trimesh.Trimesh:
    """A can: straight wall, and where ``rim`` a rolled rim 0.8 mm proud round a lid recessed
    4 mm inside it."""
    z = np.linspace(0, 96, 13)
    prof = np.column_stack([np.full(13, 33.0), z])
    if rim:
        prof = np.vstack([prof, [[33.8, 97.5], [33.8, 98.8], [33.2, 100.0], [32.2, 100.0], [32.2, 96.0]]])
    else:
        prof = np.vstack([prof, [[33.0, 100.0]]])
    return catalog.revolve(prof).mesh


@pytest.mark.parametrize("rim", [True, False])
def test_rotational_lid_recessed_inside_a_rim(tmp_path, rim):
    mesh = _can(rim)
    write_views(mesh, tmp_path / "views")
    doc = measure(load_views(tmp_path / "views"), "040101", rotational=True)
    assert doc["rotational"]
    assert ("rim" in doc) == rim, doc.get("rim")
    model = model_from_measurements(doc)[0].mesh
    assert model.is_watertight
    _, st = deviation(mesh, model)
    assert st["median_mm"] < 0.3 and st["mean_mm"] < 0.5, st
    if rim:
        assert abs(doc["rim"]["crest_radius_mm"] - 33.8) < 0.2
        assert 1.5 < doc["rim"]["depth_mm"] < 5.0
        assert any("recessed" in w for w in doc["warnings"])
        # the lid lies inside the rim, below its top: the model's top centre is open to the lid
        lid = model.ray.intersects_location([[0, 0, 150.0]], [[0, 0, -1.0]])[0]
        assert lid[:, 2].max() < 100.0 - 1.5


def test_stations_of_a_smooth_body_are_found_on_the_profiles(job_factory):
    # five profiles, the middle ones barely apart in width: the turning points of the profiles
    # do not place the stations; the search over station heights on the profiles does
    p = {"height": 237.88, "squareness": 2.0, "width_0": 108.13, "depth_0": 26.73, "width_1": 91.64, "depth_1": 23.31,
         "width_2": 89.11, "depth_2": 18.34, "width_3": 74.66, "depth_3": 24.29, "width_4": 66.41,
         "depth_4": 17.84, "z_1": 42.32, "z_2": 92.19, "z_3": 118.8}
    job, truth, _ = job_factory("050301", p)
    doc = measure(load_views(job / "views"), "050301")
    e = _errors(doc, truth)
    assert e.max() < 1.0, {k: (doc["parameters"][k], truth[k]) for k in truth}
    assert doc["refinement"]["rms_mm"] < 0.1


def test_candidates_are_measured_and_the_best_fit_kept(job_factory):
    from pipeline.measure import measure_views

    # A three-profile linear bottle that the classifier took for a curved one (first choice):
    # its own archetype fits, the wrong family does not; the four-profile bottle, as likely to
    # the classifier as a curved one is, fits no better than the true one and loses to its odds.
    job, truth, _ = job_factory("040301", seed=3)
    cands = [{"archetype": "050101", "p": 0.5}, {"archetype": "040301", "p": 0.3}, {"archetype": "040401", "p": 0.2}]
    doc = measure_views(job, "050101", candidates=cands)
    assert doc["archetype"] == "040301", doc["archetype"]
    st = json.loads((job / "measure" / "stage.json").read_text())["results"]
    assert st["chosen"] == "040301" and st["archetype"] == "040301"
    fits = {f["archetype"]: f for f in st["candidates"]}
    assert fits["040301"]["rms_mm"] < 0.2 < fits["050101"]["rms_mm"]
    assert any("fits the silhouettes better" in w for w in json.loads((job / "measure" / "stage.json").read_text())["warnings"])
    assert abs(doc["parameters"]["height"] - truth["height"]) < 0.5


def test_candidates_measured_in_worker_processes_match_one_after_the_other(job_factory, monkeypatch):
    from concurrent.futures.process import BrokenProcessPool

    import pipeline.measure as M

    job, _, _ = job_factory("040301", seed=3)
    views = load_views(job / "views")
    codes = ["050101", "040301", "040401"]
    probs = {"050101": 0.5, "040301": 0.3, "040401": 0.2}
    docs1, fits1 = M.measure_candidates(views, codes, probs, M.MeasureConfig(workers=1))
    docs2, fits2 = M.measure_candidates(views, codes, probs, M.MeasureConfig(workers=2))
    assert [f["archetype"] for f in fits2] == codes          # in the order asked, whatever ran first
    assert fits2 == fits1 and [d["parameters"] for d in docs2] == [d["parameters"] for d in docs1]

    class Broken:  # workers that died (killed for memory, say)
        def submit(self, *a, **k):
            raise BrokenProcessPool("a child process terminated abruptly")

        def shutdown(self, **k):
            pass

    monkeypatch.setattr("pipeline.measure.pool._worker_pool", lambda n: Broken())
    said = []
    docs3, fits3 = M.measure_candidates(views, codes, probs, M.MeasureConfig(workers=2), warn=said.append)
    assert fits3 == fits1 and len(said) == 1 and "one after the other" in said[0] and "BrokenProcessPool" in said[0]


def test_choose_candidate_weighs_the_classifier_odds_by_the_fit():
    import math

    from pipeline.measure import MeasureConfig
    from pipeline.measure import choose_candidate

    cfg = MeasureConfig(choice="weighted")  # the hand-weighted score

    def fit(code, p, prof, top, n):
        return {"archetype": code, "p": p, "profile_rms_mm": prof, "top_rms_mm": top,
                "rms_mm": math.hypot(prof, top or 0.0), "parameters": n}

    fits = [fit("040402", 0.5, 0.030, 0.10, 14), fit("050201", 0.3, 0.031, 0.10, 11), fit("050101", 0.2, 0.9, 0.1, 9)]
    assert choose_candidate(fits, cfg) == 0  # fits alike: the classifier's odds decide
    fits[0]["profile_rms_mm"] = 0.031 + math.log(0.5 / 0.3) / cfg.fit_weight_per_mm + 0.01  # worse by more than its odds
    assert choose_candidate(fits, cfg) == 1
    # the top outline weighs less: the same difference there does not outweigh the odds
    fits[0]["profile_rms_mm"], fits[0]["top_rms_mm"] = 0.030, 0.10 + 0.9 * math.log(0.5 / 0.3) / cfg.top_weight_per_mm
    assert choose_candidate(fits, cfg) == 0
    assert choose_candidate([{"archetype": "x", "error": "cut off"}, fits[2]], cfg) == 1
    # a candidate the classifier ruled out (p = 0: the tube outside the rotational path's
    # families) is a prior, not a veto: it wins with a decisively better fit, not a slightly better one
    tube, bottle = fit("030101", 0.0, 0.154, 0.15, 9), fit("050301", 0.11, 0.334, 0.41, 15)
    assert choose_candidate([bottle, tube], cfg) == 1
    tube["profile_rms_mm"] = 0.30
    assert choose_candidate([bottle, tube], cfg) == 0
    assert choose_candidate([bottle, dict(tube, profile_rms_mm=0.154)], MeasureConfig(choice="weighted", min_candidate_p=1e-6)) == 0


def test_shows_features_reads_the_catalog_predicate():
    from pipeline.measure import shows_features

    box = {"width": 175.6, "depth": 105.7, "height": 183.2, "bulge_front": 1.8, "bulge_side": 0.38}
    assert shows_features("020201", box) is False
    assert shows_features("020201", {**box, "bulge_front": 6.0, "bulge_side": 5.0}) is True
    assert shows_features("020201", catalog.get("020201").defaults()) is True
    # with a margin (feature_scale): a 2.5 mm dome on a 190 mm bottle against 3.8 mm, then 1.9
    low_dome = {**catalog.get("040103").defaults(), "dome_height": 2.5}
    assert shows_features("040103", low_dome) is False
    assert shows_features("040103", low_dome, 0.5) is True
    from catalog.params import visibility_scale, visible_mm

    assert visible_mm(100.0) == 3.0
    with visibility_scale(0.5):
        assert visible_mm(100.0) == 1.5
    assert visible_mm(100.0) == 3.0  # restored on leaving


def test_choose_candidate_keeps_the_simpler_of_nested_archetypes():
    """A 5-profile bottle fits a 4-profile one as well (one profile on the line between its
    neighbours): the classifier's preference for it does not win over the fewer parameters."""
    from pipeline.measure import MeasureConfig
    from pipeline.measure import choose_candidate

    cfg = MeasureConfig(choice="weighted")  # the hand-weighted score
    fits = [{"archetype": "040503", "p": 0.77, "profile_rms_mm": 0.0318, "top_rms_mm": 0.174, "rms_mm": 0.177, "parameters": 16},
            {"archetype": "040403", "p": 0.20, "profile_rms_mm": 0.0318, "top_rms_mm": 0.174, "rms_mm": 0.177, "parameters": 13},
            {"archetype": "040303", "p": 0.03, "profile_rms_mm": 0.0318, "top_rms_mm": 0.174, "rms_mm": 0.177, "parameters": 10}]
    fits[2]["profile_rms_mm"] = 0.7  # three profiles cannot: it stays out
    assert choose_candidate(fits, cfg) == 1
    # nested fits end a little apart: within the refinement's scatter it is still a tie
    fits[0]["profile_rms_mm"] = 0.030
    assert choose_candidate(fits, cfg) == 1
    # a real fifth profile fits better than the four: the five-profile archetype stays
    fits[0]["profile_rms_mm"] = 0.02
    assert choose_candidate(fits, cfg) == 0
    # other apical parts are not nested: a flat-topped archetype is no simpler version of a capped one
    fits = [dict(fits[0], profile_rms_mm=0.0318), dict(fits[1], archetype="040401")]
    assert choose_candidate(fits, cfg) == 0
    # a bulging box measured with bulges too small to show (a hull's tents) is a plain box
    fits = [{"archetype": "020201", "p": 0.84, "profile_rms_mm": 0.152, "top_rms_mm": 0.83, "rms_mm": 0.85, "parameters": 5,
             "shows_features": False},
            {"archetype": "020101", "p": 0.13, "profile_rms_mm": 0.418, "top_rms_mm": 1.11, "rms_mm": 1.19, "parameters": 3,
             "shows_features": None}]
    assert choose_candidate(fits, cfg) == 1
    assert choose_candidate(fits, MeasureConfig(choice="weighted", require_features=False)) == 0
    assert choose_candidate(fits[:1], cfg) == 0  # none shows them: the fit still decides
    # ... but not when every archetype that shows its features fits far worse (here a box
    # 1.8 mm RMS worse than a curved bottle whose profiles were measured just under the
    # catalog's size): the features are there
    fits = [{"archetype": "050201", "p": 0.011, "profile_rms_mm": 0.658, "top_rms_mm": 0.483, "rms_mm": 0.81, "parameters": 12,
             "shows_features": False},
            {"archetype": "020102", "p": 0.003, "profile_rms_mm": 2.515, "top_rms_mm": 2.511, "rms_mm": 3.5, "parameters": 4,
             "shows_features": True}]
    assert choose_candidate(fits, cfg) == 0
    assert choose_candidate(fits, MeasureConfig(choice="weighted", feature_release_mm=3.0)) == 1
    # an outline that cannot be compared earns nothing: it takes the worst of the others'
    fits = [{"archetype": "020104", "p": 0.5, "profile_rms_mm": 0.08, "top_rms_mm": None, "rms_mm": 0.08, "parameters": 4},
            {"archetype": "040101", "p": 0.2, "profile_rms_mm": 0.002, "top_rms_mm": 0.13, "rms_mm": 0.13, "parameters": 5}]
    assert choose_candidate(fits, cfg) == 1


@pytest.mark.parametrize("roof_mm", [4.0, 0.7])
def test_a_hull_roof_over_a_flat_top_is_not_the_top(tmp_path, roof_mm):
    # a box as a visual hull carves it when no camera looks along its top: a roof of 4 mm, or
    # one under a millimetre, which still narrows the top rows of the front view to a half
    box = trimesh.creation.box((120.0, 70.0, 90.0))
    box.apply_translation([0, 0, 45.0])
    ridge = np.array([[-30.0, 0.0, 90.0 + roof_mm], [30.0, 0.0, 90.0 + roof_mm]])
    hull = trimesh.convex.convex_hull(np.vstack([box.vertices, ridge]))
    write_views(hull, tmp_path / "views")
    doc = measure(load_views(tmp_path / "views"), "020101")
    assert abs(doc["parameters"]["height"] - 90.0) < (0.5 if roof_mm > 1 else 0.3), doc["parameters"]
    assert doc["refinement"]["rms_mm"] < 0.15
    assert abs(doc["parameters"]["width"] - 120.0) < 0.5 and abs(doc["parameters"]["depth"] - 70.0) < 0.5
    assert any("roof" in w for w in doc["warnings"]), doc["warnings"]
    # the box itself: no roof found, its top where it is
    write_views(box, tmp_path / "plain")
    doc = measure(load_views(tmp_path / "plain"), "020101")
    assert abs(doc["parameters"]["height"] - 90.0) < 0.3 and not any("roof" in w for w in doc["warnings"])


def test_a_roof_over_a_cap_is_not_the_top(tmp_path):
    """A capped bottle's hull: a 3 mm roof over the cap's flat top (no camera looks along it).
    The cap is measured under it, not 3 mm taller: walking down the roof's steep part, then its
    foot (which widens by less than ROOF_SLOPE per mm) down to the rim."""
    a = catalog.get("040102")
    p = a.defaults()
    mesh = a.build(p).mesh
    top = float(mesh.bounds[1, 2])
    roof = trimesh.creation.cone(radius=p["cap_diameter"] / 2, height=3.0, sections=64)
    roof.apply_translation([0, 0, top])
    write_views(trimesh.util.concatenate([mesh, roof]), tmp_path / "views")
    doc = measure(load_views(tmp_path / "views"), "040102")
    assert abs(doc["parameters"]["height"] - p["height"]) < 0.4, doc["parameters"]
    assert abs(doc["parameters"]["cap_height"] - p["cap_height"]) < 0.5, doc["parameters"]
    assert any("roof" in w for w in doc["warnings"]), doc["warnings"]


def test_a_thin_section_is_not_fitted_into_a_diamond(tmp_path):
    """A 128 x 20 mm elliptical bottle (squareness 2.1): the diagonal view's residual is flat
    below 1.5, and a least squares started at 3 once ended there (1.08), with a top outline
    5 mm off that turned the classifier's right code down."""
    from pipeline.measure import top_outline_rms

    a = catalog.get("040102")
    p = {"height": 101.747, "squareness": 2.101, "width_0": 128.175, "depth_0": 19.566, "neck_diameter": 7.744,
         "cap_diameter": 8.231, "shoulder_height": 9.942, "neck_height": 5.1, "cap_height": 8.544}
    write_views(a.build(p).mesh, tmp_path / "views", names=("front", "right", "top", "bottom", "front_right"))
    views = load_views(tmp_path / "views")
    doc = measure(views, "040102")
    assert abs(doc["parameters"]["squareness"] - 2.101) < 0.1, doc["parameters"]
    assert top_outline_rms(views, "040102", doc) < 0.3
