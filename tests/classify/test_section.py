"""The section cue: superellipse against (rounded) rectangle from the top view's outline."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from pipeline.classify import Cascade, ClassifierModelError, MODELS_DIR, section
from pipeline.classify.runtime import load_manifest
from training import dataset, section_fit

TH = np.linspace(0.0, 2 * np.pi, section.DIRECTIONS, endpoint=False)
U = np.stack([np.cos(TH), np.sin(TH)], 1)


def _swept(support_s: np.ndarray, d: tuple[float, float], c: tuple[float, float]) -> np.ndarray:
    """Support function of a section swept along segment d and shifted by c."""
    return support_s + np.maximum(0.0, U @ np.asarray(d)) + U @ np.asarray(c)


def _se(a, b, n, phi=0.0):
    q = n / (n - 1)
    return (np.abs(a * np.cos(TH - phi)) ** q + np.abs(b * np.sin(TH - phi)) ** q) ** (1 / q)


def _rr(a, b, r, phi=0.0):
    return (a - r) * np.abs(np.cos(TH - phi)) + (b - r) * np.abs(np.sin(TH - phi)) + r


def test_support_function_of_a_rectangle_mask():
    m = np.zeros((100, 120), bool)
    m[20:60, 10:90] = True  # 80 px wide, 40 px tall
    h = section.support_function(m)
    q = section.DIRECTIONS // 4
    assert h[0] + h[2 * q] == pytest.approx(80.0, abs=0.01)  # the boundary at level 0.5: pixel edges
    assert h[q] + h[3 * q] == pytest.approx(40.0, abs=0.01)
    # 45 degrees: the corners, (40 + 20) / sqrt(2) from the centre, less the half pixel the level
    # line cuts off each corner between the last pixel centres
    k = section.DIRECTIONS // 8
    assert h[k] + h[5 * k] == pytest.approx(2 * (60 - 0.5) / np.sqrt(2), abs=0.01)
    with pytest.raises(ValueError, match="empty"):
        section.support_function(np.zeros((10, 10), bool))


def test_fit_recovers_a_leaning_superellipse_and_rounded_rectangle():
    h = _swept(_se(60.0, 35.0, 3.2, 0.04), (6.0, -4.0), (3.0, 1.0))
    rms, x = section.fit_width(h, "superellipse")
    assert rms < 0.01
    a, b, n, dx, dy, phi = x
    assert a == pytest.approx(60.0, abs=0.05) and b == pytest.approx(35.0, abs=0.05) and n == pytest.approx(3.2, abs=0.02)
    assert np.allclose(np.abs([dx, dy]), [6.0, 4.0], atol=0.05) and dx * dy < 0 and phi == pytest.approx(0.04, abs=0.002)
    # the same outline is no rounded rectangle
    assert section.fit_width(h, "rounded")[0] > 20 * rms
    h = _swept(_rr(50.0, 30.0, 9.0, -0.03), (0.0, 7.0), (0.0, 0.0))
    rms, x = section.fit_width(h, "rounded")
    assert rms < 0.01 and x[2] == pytest.approx(9.0 / 30.0, abs=0.005)
    assert abs(x[4]) == pytest.approx(7.0, abs=0.05) and x[5] == pytest.approx(-0.03, abs=0.002)
    # a sharp rectangle: corner share 0, and no superellipse of exponent 2-5 fits it
    h = _swept(_rr(50.0, 30.0, 0.0), (3.0, 3.0), (0.0, 0.0))
    rms, x = section.fit_width(h, "rounded")
    assert rms < 0.01 and x[2] < 0.01
    assert section.fit_width(h, "superellipse")[0] > 1.0
    with pytest.raises(ValueError, match="kind"):
        section.fit_width(h, "ellipse")


def _rendered_features(code: str, seed: int) -> np.ndarray:
    spec = dataset.ProductSpec(0, code, "catalog", seed)
    m = dataset.tilt(dataset.build_mesh(spec), np.random.default_rng(seed + 1), 3.0)
    return section.features(dataset.top_support(dataset.posed(m)))


def test_rendered_bottles_and_boxes_are_told_apart_by_the_shipped_cue():
    cue = section.SectionCue.from_manifest(load_manifest(MODELS_DIR)["section"])
    for code, kind in (("040101", "superellipse"), ("020102", "rounded"), ("020101", "sharp"), ("020103", "sharp")):
        for seed in (11, 12):
            f = _rendered_features(code, seed)
            log_se, log_rr, share = f
            if kind == "superellipse":
                assert log_se < log_rr - 0.5, (code, f)
            else:
                assert log_rr < log_se - 0.5, (code, f)
                assert (share > 0.2) if kind == "rounded" else (share < 0.1), (code, f)
            q = cue.probabilities(f)
            assert section.KINDS[int(np.argmax(q))] == kind and q.max() > 0.8, (code, q)
            assert q.sum() == pytest.approx(1.0)


def test_fuse_multiplies_the_cue_into_the_bottle_against_box_decision():
    fl = ["0201", "0301", "0401", "0501"]
    sl = ["01", "02", "03", "04"]
    p = np.array([0.5, 0.2, 0.2, 0.1])
    cb = np.array([0.6, 0.3, 0.1, 0.0])
    p2, cb2 = section.fuse(p, fl, cb, sl, np.array([0.9, 0.05, 0.05]))
    assert p2[0] + p2[2] == pytest.approx(0.7) and p2[1] == 0.2 and p2[3] == 0.1  # the pair keeps its mass
    # box likelihood: 0.3 x 0.05 + 0.7 x 0.05; bottle 0.9
    assert p2[2] / p2[0] == pytest.approx((0.2 * 0.9) / (0.5 * 0.05))
    assert cb2.sum() == pytest.approx(1.0) and cb2[3] == 0.0
    # a rounded outline moves the box's second level to the rounded-edge box
    _, cb3 = section.fuse(p, fl, cb, sl, np.array([0.05, 0.9, 0.05]))
    assert cb3[1] == pytest.approx(0.3 * 0.9 / (0.3 * 0.9 + 0.7 * 0.05))


def test_logistic_fit_on_separable_features():
    rng = np.random.default_rng(0)
    X = np.concatenate([rng.normal(m, 0.1, (40, 3)) for m in ((0, 1, 0.5), (1, 0, 0.5), (1, 0, 0))])
    y = np.repeat([0, 1, 2], 40)
    rec = section_fit.fit_logistic(X, y)
    assert rec["accuracy"] == 1.0 and rec["kinds"] == list(section.KINDS)
    cue = section.SectionCue.from_manifest(rec)
    assert np.argmax(cue.probabilities([1, 0, 0.5])) == 1 and cue.probabilities([0, 1, 0.5])[0] > 0.9


def test_augment_adds_a_bounded_smooth_error():
    rng = np.random.default_rng(3)
    h = _se(60.0, 35.0, 3.0)
    for _ in range(20):
        e = section_fit.augment(h, rng) - h
        assert np.sqrt(np.mean(e ** 2)) <= section_fit.NOISE_PX + 0.3
    assert not np.allclose(section_fit.augment(h, rng), h)


def _box_logits(cas: Cascade, p_box: float) -> dict[str, np.ndarray]:
    st = cas.stages
    lo = {}
    for head in ("catalogable", "first_level", "second_level"):
        lo[head] = np.full(len(st[head]["classes"]), -30.0)
    lo["catalogable"][st["catalogable"]["classes"].index("catalogable")] = 30.0
    fl = st["first_level"]["classes"]
    t = st["first_level"]["temperature"]
    lo["first_level"][fl.index("0201")] = t * np.log(p_box)
    lo["first_level"][fl.index("0401")] = t * np.log(1 - p_box)
    lo["second_level"][st["second_level"]["classes"].index("01")] = 0.0
    return lo


def test_the_cascade_reads_the_cue_only_with_a_top_view_support():
    cas = Cascade.load()
    if cas.profile_net:  # the profile network's odds stay out of this product of experts
        cas.profile_net = None
    lo = _box_logits(cas, 0.7)
    bottle = dataset.posed(dataset.tilt(dataset.build_mesh(dataset.ProductSpec(0, "040101", "catalog", 21)),
                                        np.random.default_rng(22), 3.0))
    sup = dataset.top_support(bottle)
    assert cas.decide(lo).first_level == "0201"
    r = cas.decide(lo, support=sup)
    assert r.first_level == "0401" and r.archetype[:4] == "0401"
    assert r.features["section"]["p"]["superellipse"] > 0.9
    calls = []
    cas.decide(_box_logits(cas, 1 - 1e-6), support=lambda: calls.append(1) or sup)
    assert calls == [1]
    # a product nowhere near the pair does not pay for the fit
    lo_far = _box_logits(cas, 0.5)
    fl = cas.stages["first_level"]["classes"]
    lo_far["first_level"][:] = -30.0
    lo_far["first_level"][fl.index("0301")] = 0.0
    cas.decide(lo_far, support=lambda: calls.append(2) or sup)
    assert calls == [1]


def test_a_malformed_section_entry_is_refused(tmp_path):
    d = tmp_path / "models"
    shutil.copytree(MODELS_DIR, d)
    man = json.loads((d / "MANIFEST.json").read_text())
    man["section"]["weights"] = [[1.0, 2.0]]
    (d / "MANIFEST.json").write_text(json.dumps(man))
    with pytest.raises(ClassifierModelError, match="section"):
        Cascade.load(d)


def test_views_scale_is_read_from_views_json(tmp_path):
    from pipeline.classify import ViewsInputError, views_scale

    assert views_scale(tmp_path, "top") == section.MM_PER_PX  # no views.json: the views stage's default
    (tmp_path / "views.json").write_text(json.dumps({"views": {"top": {"mm_per_px": 0.5}}}))
    assert views_scale(tmp_path, "top") == 0.5
    (tmp_path / "views.json").write_text(json.dumps({"views": {"top": {"mm_per_px": -1}}}))
    with pytest.raises(ViewsInputError, match="mm_per_px"):
        views_scale(tmp_path, "top")
    # the support function is in pixels of MM_PER_PX whatever the silhouette's scale
    m = np.zeros((60, 80), bool)
    m[10:30, 10:50] = True
    h = section.support_function(m, 0.5)
    assert h[0] + h[section.DIRECTIONS // 2] == pytest.approx(40 * 0.5 / section.MM_PER_PX, abs=0.01)
