"""The shipped cascade, run with onnxruntime alone."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import trimesh

from pipeline.classify import (ClassifyConfig, Cascade, ModelChecksumError, ClassifierModelError, ViewsInputError, classify,
                               classify_silhouettes, load_manifest, MODELS_DIR)
from pipeline.classify import labels, preprocess
from pipeline.classify.runtime import softmax
from training import dataset, shapes


@pytest.fixture(scope="module")
def cascade():
    return Cascade.load()


def test_manifest_records_training_and_checksums():
    man = load_manifest(MODELS_DIR)
    assert man["training"]["data_seed"] != man["heldout"]["data_seed"]
    for name, meta in man["files"].items():
        f = MODELS_DIR / name
        assert f.stat().st_size == meta["bytes"]
        assert len(meta["sha256"]) == 64
        assert f.stat().st_size < 20e6
    for h in labels.STAGES:
        acc = man["stages"][h]["accuracy"]
        chance = 1 / len(man["stages"][h]["classes"])
        assert chance < acc["val"] <= 1.0 and chance < acc["test"] <= 1.0
        assert 0.2 < man["stages"][h]["temperature"] < 10
    assert set(man["codes"]) == set(labels.all_codes())


def _flip_a_byte(f) -> None:
    b = bytearray(f.read_bytes())
    b[len(b) // 2] ^= 0xFF
    f.write_bytes(bytes(b))


def test_checksum_mismatch_is_refused(tmp_path):
    d = tmp_path / "models"
    shutil.copytree(MODELS_DIR, d)
    man = json.loads((d / "MANIFEST.json").read_text())
    _flip_a_byte(d / man["model"])
    with pytest.raises(ModelChecksumError, match="sha256"):
        Cascade.load(d)
    with pytest.raises(ModelChecksumError):
        classify_silhouettes({}, ClassifyConfig(models_dir=str(d)))
    (d / "MANIFEST.json").unlink()
    with pytest.raises(ClassifierModelError, match="MANIFEST.json is missing"):
        Cascade.load(d)


def test_cascade_on_fresh_products(cascade, fresh_products):
    right_cat = right_code = in_cands = 0
    for spec, sils in fresh_products:
        r = cascade.classify(sils)
        right_cat += r.catalogable == (spec.code is not None)
        right_code += (r.archetype == spec.code) if spec.code else (not r.catalogable)
        in_cands += spec.code in [c["archetype"] for c in r.candidates]
        assert len(r.candidates) == 3
        assert all(0 <= c["p"] <= 1 for c in r.candidates)
        assert r.candidates[0]["p"] >= r.candidates[1]["p"] >= r.candidates[2]["p"]
        if r.catalogable:
            assert r.archetype in labels.all_codes() and r.archetype[:4] == r.first_level
            assert set(r.confidence) == set(labels.STAGES)
        else:
            assert r.archetype is None and set(r.confidence) == {"catalogable"}
    n = len(fresh_products)
    # as good as the manifest says the model is on its held-out set (3 standard deviations)
    held = load_manifest()["heldout"]

    def floor(p: float) -> float:
        return n * p - 3 * np.sqrt(n * p * (1 - p)) - 0.5

    # a quarter of these are not catalogable, the harder class (about 90% right on fresh seeds)
    assert right_cat >= floor(0.9), f"catalogable right for {right_cat}/{n}"
    assert right_code >= floor(min(held["code"][2], 0.99)), f"code (or not catalogable) right for {right_code}/{n}"
    assert in_cands >= right_code


def test_needs_review_below_threshold(fresh_products):
    spec, sils = fresh_products[0]
    strict = classify_silhouettes(sils, ClassifyConfig(threshold=1.0))
    assert strict.needs_review
    assert len(strict.candidates) >= 5 and len({c["archetype"] for c in strict.candidates}) == len(strict.candidates)
    assert {c["archetype"][:2] for c in strict.candidates if c["archetype"]} == {"01", "02", "03", "04", "05"}
    lax = classify_silhouettes(sils, ClassifyConfig(threshold=0.0))
    assert not lax.needs_review
    assert lax.archetype == strict.archetype and lax.confidence == strict.confidence


def test_onnx_outputs_match_the_manifest(cascade, fresh_products):
    (_, a), (_, b) = fresh_products[3], fresh_products[-1]
    ia, fa, pa, _ = cascade.inputs(a)
    ib, fb, pb, _ = cascade.inputs(b)
    assert ia.shape == (1, len(cascade.views), cascade.size, cascade.size) and ia.dtype == np.float32
    assert fa.shape == (1, preprocess.N_FEATURES)
    assert pa.shape == (1, preprocess.PROFILE_CHANNELS, preprocess.PROFILE_SAMPLES)
    one = cascade.logits_batch(ia, fa, pa)
    both = cascade.logits_batch(np.concatenate([ia, ib]), np.concatenate([fa, fb]), np.concatenate([pa, pb]))
    for h in labels.STAGES:
        assert one[h].shape == (1, len(cascade.stages[h]["classes"]))
        np.testing.assert_allclose(both[h][0], one[h][0], atol=1e-4)
        p = softmax(one[h][0], cascade.stages[h]["temperature"])
        assert abs(p.sum() - 1) < 1e-9
    # a mirrored product is the same product: the catalogable decision does not change
    mir = {k: v[:, ::-1] for k, v in a.items()}
    assert cascade.classify(mir).catalogable == cascade.classify(a).catalogable


def test_rotational_path(cascade):
    import catalog

    rng = np.random.default_rng(31)
    a = catalog.get("040201")
    can = a.build(a.sample(rng, rotational=True), rotational=True).mesh
    r = cascade.classify(dataset.render_silhouettes(can))
    assert r.features["top_circle_iou"] > 0.97 and r.features["bottom_circle_iou"] > 0.97
    assert r.rotational and r.catalogable and r.archetype[:2] in ("04", "05")
    box = catalog.get("020101").build(None).mesh
    rb = cascade.classify(dataset.render_silhouettes(box, mm_per_px=0.2), 0.2)
    assert not rb.rotational and rb.features["top_circle_iou"] < 0.9
    # the section cue read the box's top view at the views' scale: a sharp rectangle, a box
    # (the lid, flat or arched, is the networks' to tell)
    assert rb.archetype[:4] == "0201" and rb.archetype != "020102" and rb.features["section"]["p"]["sharp"] > 0.9
    assert r.features["front_side_spread"] < 0.02


def test_a_tube_with_a_circular_outline_from_above_does_not_take_the_rotational_path(cascade):
    import catalog

    a = catalog.get("030101")
    p = dict(a.schema.defaults())
    p.update(body_diameter=40.0, crimp_width=40.0, crimp_thickness=3.0)
    sils = dataset.render_silhouettes(a.build(p).mesh)
    prof = preprocess.profile_curves(sils)
    # the front view keeps the body's width up to the crimp, the side view narrows to 3 mm
    assert preprocess.front_side_spread(prof) > 0.3
    r = cascade.classify(sils)
    assert r.features["top_circle_iou"] > 0.95 and r.features["bottom_circle_iou"] > 0.95
    assert not r.rotational and r.features["front_side_spread"] > preprocess.ROTATIONAL_SPREAD
    assert r.archetype == "030101"
    # with the side-view test switched off, the same silhouettes are forced into families 04/05
    forced = Cascade.load(rotational_spread=1.0).classify(sils)
    assert forced.rotational and forced.archetype[:2] in ("04", "05")


def test_front_side_spread_reads_the_widths_of_the_two_views():
    L = preprocess.PROFILE_SAMPLES
    prof = np.zeros((preprocess.PROFILE_CHANNELS, L), np.float32)
    prof[0] = prof[1] = 0.4
    assert preprocess.front_side_spread(prof) == 0.0
    prof[1, L // 2:] = 0.1  # the side view narrower by 0.3 over the upper half
    assert preprocess.front_side_spread(prof) == pytest.approx(0.3 / 0.4)
    prof[1, :] = 0.4
    prof[1, -L // 8:] = 0.1  # over an eighth of the heights only: below the 75th percentile
    assert preprocess.front_side_spread(prof) == 0.0
    assert preprocess.front_side_spread(np.zeros_like(prof)) == 0.0


def _write_views(job, mesh):
    from pipeline.stage import open_stage
    from pipeline.views import render_ortho, VIEW_AXES

    with open_stage(job, "views", inputs={}, config=None) as st:
        entries = {}
        for n in VIEW_AXES:
            ov = render_ortho(mesh, n, 0.2, 2.0)
            cv2.imwrite(str(st.dir / f"silhouette_{n}.png"), ov.silhouette.astype(np.uint8) * 255)
            entries[n] = {**ov.to_json(), "silhouette": f"silhouette_{n}.png"}
        (st.dir / "views.json").write_text(json.dumps({"views": entries, "mm_per_px": 0.2}))


def test_stage_writes_classification(tmp_path):
    import catalog

    job = tmp_path / "job"
    _write_views(job, catalog.get("050102").build(None).mesh)
    out = classify(job)
    doc = json.loads((job / "classify" / "classification.json").read_text())
    st = json.loads((job / "classify" / "stage.json").read_text())
    assert doc["catalogable"] is True and doc["archetype"][:2] in ("04", "05")
    assert out["archetype"] == doc["archetype"]
    assert st["results"]["archetype"] == doc["archetype"] and st["outputs"]["classification"] == "classification.json"
    assert doc["models"]["sha256"] == {k: v["sha256"] for k, v in load_manifest().get("files").items()}
    assert "cascade" in st["timings_s"]


def test_the_stage_leaves_a_catalogable_products_levels_to_the_measure_stages_review(tmp_path):
    """With review_levels 'catalogable' (the default) an unsure first or second level is noted,
    not sent to review: the measure stage's calibrated review weighs it; 'all' sends it."""
    import catalog

    from pipeline.classify import ClassifyConfig

    job = tmp_path / "job"
    _write_views(job, catalog.get("050102").build(None).mesh)
    classify(job, ClassifyConfig(threshold=1.0))
    doc = json.loads((job / "classify" / "classification.json").read_text())
    st = json.loads((job / "classify" / "stage.json").read_text())
    assert doc["catalogable"] is True and "first_level" in doc["unsure"]
    assert doc["needs_review"] is ("catalogable" in doc["unsure"]) and st["results"]["needs_review"] is doc["needs_review"]
    assert any("the measure stage's review weighs it" in w for w in st["warnings"]) or doc["needs_review"]
    classify(job, ClassifyConfig(threshold=1.0, review_levels="all"))
    doc = json.loads((job / "classify" / "classification.json").read_text())
    assert doc["needs_review"] is True and doc["unsure"]


def test_missing_or_empty_views_are_named(tmp_path):
    from pipeline.classify import read_silhouettes

    with pytest.raises(ViewsInputError, match="silhouette_front.png is missing"):
        read_silhouettes(tmp_path)
    for n in ("front", "right", "top", "bottom"):
        cv2.imwrite(str(tmp_path / f"silhouette_{n}.png"), np.zeros((20, 20), np.uint8))
    with pytest.raises(ViewsInputError, match="empty"):
        read_silhouettes(tmp_path)


def test_symmetry_features_separate_symmetric_from_not():
    import catalog

    box = dataset.render_silhouettes(catalog.get("020102").build(None).mesh)
    _, fb = preprocess.product_inputs(box)
    _, mesh = shapes.negative(np.random.default_rng(3), "jug")
    _, fj = preprocess.product_inputs(dataset.render_silhouettes(mesh))
    assert fb[0] > 0.97 and fb[5] > 0.97  # front and side mirror overlap about the vertical
    assert fj[0] < 0.9  # the handle breaks the front view's symmetry
    assert fb.shape == (preprocess.N_FEATURES,) and np.all((fb >= 0) & (fb <= 1))


def test_profile_neighbours_join_the_candidates(fresh_products):
    from pipeline.classify.runtime import profile_neighbours

    codes = labels.all_codes()
    assert profile_neighbours("050204", codes) == ["050104", "050304"]
    assert profile_neighbours("040101", codes) == ["040201"]  # no bottle of 0 profiles
    assert profile_neighbours("020101", codes) == [] and profile_neighbours("030101", codes) == []
    for spec, sils in fresh_products:
        plain = classify_silhouettes(sils, ClassifyConfig(neighbour_candidates=0))
        wide = classify_silhouettes(sils, ClassifyConfig(neighbour_candidates=2))
        listed = [c["archetype"] for c in wide.candidates]
        assert listed[:len(plain.candidates)] == [c["archetype"] for c in plain.candidates]
        assert len(set(listed)) == len(listed)
        firsts = [c["archetype"] for c in plain.candidates if c["archetype"]][:2]
        for c in firsts:
            assert set(profile_neighbours(c, codes)) <= set(listed)
        assert wide.archetype == plain.archetype and wide.confidence == plain.confidence


def test_profile_network_joins_the_shipped_cascade(cascade, fresh_products, tmp_path):
    """The shipped second network: its output read into the bottles' first level only, the shared
    network's bottle mass kept; a tampered file or an incomplete manifest entry refused."""
    from pipeline.classify.runtime import fuse_first_level

    pn = cascade.profile_net
    assert pn and pn["model"] in cascade.manifest["files"] and 0.5 < pn["accuracy"]["val"] <= 1.0
    fl = cascade.stages["first_level"]["classes"]
    assert set(pn["classes"]) == {c for c in fl if c[:2] in ("04", "05")}
    for _, sils in fresh_products[:6]:
        img, feats, prof, cans = cascade.inputs(sils)
        lo = cascade.logits_batch(img, feats, prof)
        assert lo[pn["output"]].shape == (1, len(pn["classes"]))
        res = cascade.decide({k: v[0] for k, v in lo.items()}, cans, feats)
        shared = softmax(lo["first_level"][0], cascade.stages["first_level"]["temperature"])
        if not res.rotational:
            want = fuse_first_level(shared, fl, softmax(lo[pn["output"]][0], pn["temperature"]), pn["classes"],
                                    pn["weight"])
            got = np.array([res.probabilities["first_level"][c] for c in fl])
            np.testing.assert_allclose(got, want, atol=1e-4)
            bottles = [i for i, c in enumerate(fl) if c in pn["classes"]]
            assert abs(got[bottles].sum() - shared[bottles].sum()) < 1e-3
    d = tmp_path / "models"
    shutil.copytree(MODELS_DIR, d)
    _flip_a_byte(d / pn["model"])
    with pytest.raises(ModelChecksumError, match="profile.onnx"):
        Cascade.load(d)
    shutil.copy(MODELS_DIR / pn["model"], d / pn["model"])
    man = json.loads((d / "MANIFEST.json").read_text())
    del man["profile_net"]["weight"]
    (d / "MANIFEST.json").write_text(json.dumps(man))
    with pytest.raises(ClassifierModelError, match="lacks weight"):
        Cascade.load(d)
