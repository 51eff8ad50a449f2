"""Training-set generation: splits, negatives, standardisation and augmentation."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.classify import labels, preprocess
from training import dataset, shapes


def test_split_is_by_product_and_70_20_10():
    specs = dataset.plan(5, 20, 40)
    split = dataset.split_of(specs, 5)
    assert set(split) == {s.index for s in specs}
    n = len(specs)
    counts = {k: sum(1 for v in split.values() if v == k) for k in dataset.SPLITS}
    assert abs(counts["train"] / n - 0.7) < 0.03 and abs(counts["val"] / n - 0.2) < 0.03
    # every first-level class is in every split
    for fl in {s.code[:4] if s.code else None for s in specs}:
        assert {split[s.index] for s in specs if (s.code[:4] if s.code else None) == fl} == set(dataset.SPLITS)
    # same seed, same plan; another seed, other products
    assert [s.seed for s in dataset.plan(5, 20, 40)] == [s.seed for s in specs]
    assert [s.seed for s in dataset.plan(6, 20, 40)] != [s.seed for s in specs]


def test_plan_balances_first_levels():
    specs = dataset.plan(1, 6, 7)
    fl = [s.code[:4] for s in specs if s.code]
    assert {f: fl.count(f) for f in set(fl)} == {f: 6 for f in labels.first_levels()}
    assert sorted(s.kind for s in specs if s.code is None) == sorted(shapes.KINDS)


@pytest.mark.parametrize("kind", shapes.KINDS)
def test_negative_shapes_stand_on_the_plate(kind):
    _, m = shapes.negative(np.random.default_rng(11), kind)
    lo, hi = m.bounds
    assert abs(lo[2]) < 1e-6 and 20 < hi[2] < 400
    assert np.allclose((lo[:2] + hi[:2]) / 2, 0, atol=1e-6)


def test_canvases_share_one_scale_and_pad():
    w, h = 60, 150  # a 60 x 150 front view and a 60 x 60 top view
    sils = {"front": np.zeros((200, 100), bool), "top": np.zeros((100, 100), bool)}
    sils["front"][20:20 + h, 20:20 + w] = True
    sils["top"][10:10 + w, 10:10 + w] = True
    c = preprocess.canvases(sils, ("front", "top"))
    n = preprocess.CANVAS
    ys, xs = np.nonzero(c["front"])
    assert abs((ys.max() - ys.min() + 1) - n / preprocess.PAD) <= 2  # the largest extent fills 1/PAD
    ys2, xs2 = np.nonzero(c["top"])
    assert abs((xs2.max() - xs2.min() + 1) - w / h * n / preprocess.PAD) <= 2  # same scale as the front
    assert abs((xs.max() + xs.min()) / 2 - n / 2) <= 1.5


def test_augmentation_keeps_the_shape_whole():
    rng = np.random.default_rng(0)
    can = np.zeros((128, 128), np.uint8)
    can[14:114, 40:88] = 255  # as tall as the padding allows
    for _ in range(20):
        a = dataset.augment(can, rng)
        assert a.dtype == np.uint8 and set(np.unique(a)) <= {0, 255}
        area = np.count_nonzero(a) / np.count_nonzero(can)
        assert 0.8 < area < 1.2
        n, lab, stats, _ = cv2.connectedComponentsWithStats(a)
        big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        x, y, w, h = stats[big, :4]
        assert x > 0 and y > 0 and x + w < 128 and y + h < 128  # the black padding: a rotation cuts nothing
    assert not np.array_equal(dataset.augment(can, np.random.default_rng(1)), dataset.augment(can, np.random.default_rng(2)))


def test_rendered_views_match_the_views_stage_axes():
    import catalog

    a = catalog.get("020101")
    p = a.defaults()
    m = a.build(p).mesh
    sils = dataset.render_silhouettes(m, ("front", "right", "top"))
    w, d, h = m.extents
    # front: width by height; long footprint axis along X
    ys, xs = np.nonzero(sils["front"])
    assert abs((np.ptp(xs) + 1) / (np.ptp(ys) + 1) - max(w, d) / h) < 0.03
    ys, xs = np.nonzero(sils["right"])
    assert abs((np.ptp(xs) + 1) / (np.ptp(ys) + 1) - min(w, d) / h) < 0.05


def test_fast_silhouettes_match_the_views_stage_rasteriser():
    import catalog
    from pipeline.views import render_ortho

    a = catalog.get("050302")
    m = a.build(a.sample(np.random.default_rng(4))).mesh
    mm = float(max(m.extents)) / 200
    for n in ("front", "right", "top", "bottom"):
        ref = render_ortho(m, n, mm, 2 * mm).silhouette
        got = dataset.fill_silhouette(m, n, mm, 2 * mm)
        assert got.shape == ref.shape
        # same pixel grid; they differ only in a few pixels the outline cuts (measured over 36
        # views of random products: 8% of the outline on average, up to 16% for squarish sections)
        perimeter = np.count_nonzero(ref ^ cv2.erode(ref.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool))
        assert np.count_nonzero(got ^ ref) < perimeter / 5, n


def test_profile_curves_of_a_linear_bottle():
    """Widths against the parameters, the same at 0.2 mm/px as at the training resolution, and
    the slope changes sign at the middle profile of a 3-profile bottle with a waist."""
    import catalog
    from pipeline.views import render_ortho

    a = catalog.get("040301")  # 3 profiles, flat top
    p = {**a.defaults(), "width_0": 80, "width_1": 60, "width_2": 80, "depth_0": 50, "depth_1": 50, "depth_2": 50,
         "z_1": 60, "height": 150, "squareness": 2.0}
    m = a.build(p).mesh
    fine = preprocess.profile_curves({v: render_ortho(m, v, 0.2, 2.0).silhouette for v in ("front", "right")})
    coarse = preprocess.profile_curves(dataset.render_silhouettes(m, ("front", "right")))
    n = preprocess.PROFILE_SAMPLES
    assert fine.shape == (preprocess.PROFILE_CHANNELS, n)
    assert abs(fine[0, 1] - 80 / 150) < 0.01 and abs(fine[0, n - 2] - 80 / 150) < 0.01  # base and top, / height
    k = int(round(60 / 150 * n))
    assert abs(fine[0, k] - 60 / 150) < 0.01  # the waist
    assert np.allclose(fine[1, 2:-2], 50 / 150, atol=0.01)  # the depth does not change
    assert np.abs(coarse[:2] - fine[:2]).max() < 0.01  # widths independent of the resolution
    # slope of the front width: -1/3, then 2/9 per unit of relative height, as asinh(20 x slope)
    assert abs(fine[2, k - 10] - np.arcsinh(-20 / 3)) < 0.2 and abs(fine[2, k + 10] - np.arcsinh(20 * 2 / 9)) < 0.2
    assert int(np.argmax(fine[4])) in range(k - 3, k + 4) and fine[4, k] > 1.0  # the slope changes at the waist
    assert np.abs(fine[4, k + 15:n - 10]).max() < 0.2 and np.abs(fine[3, 10:n - 10]).max() < 0.2  # nowhere else
    assert np.abs(fine[6, 2:-2]).max() < 0.01  # centred rows: a symmetric product


def test_random_bottles_show_their_profiles():
    """The catalog's sampling predicate: every profile of a random 04/05 product moves the outline
    visibly, and validation still takes parameters that the predicate would not draw."""
    import catalog
    from catalog.families.bottles import profile_deviations, CURVED_TOPS, LINEAR_TOPS, _overall
    from catalog.params import visible_mm

    rng = np.random.default_rng(8)
    for code in ("040201", "040303", "040502", "050104", "050302"):
        a = catalog.get(code)
        linear = code[:2] == "04"
        n = int(code[2:4]) + (0 if linear else 2)
        top = (LINEAR_TOPS if linear else CURVED_TOPS)[int(code[4:])]
        for rot in (False, True):
            for _ in range(5):
                p = a.sample(rng, rotational=rot)
                v = visible_mm(max(_overall(n, top)(p)))
                assert min(profile_deviations(p, n, top, linear)) >= v - 1e-9, (code, p)
    a = catalog.get("040301")
    flat = {**a.defaults(), "width_1": 68.0, "depth_1": 46.0, "width_0": 66.0, "width_2": 70.0, "depth_0": 44.0,
            "depth_2": 48.0}
    a.validate(flat)  # a middle profile on the straight line is valid ...
    assert not a.schema.accepts(flat)  # ... but never drawn at random


def test_conditioned_profiles_do_not_see_pixel_steps():
    """A binary view at 0.5 mm/px (as the benchmark's rig views) and the training render's covered
    shares give the network the same slopes once conditioned: pixel steps are not slope changes."""
    import catalog
    from pipeline.views import render_ortho

    a = catalog.get("040101")  # one profile: straight walls, flat top
    p = {**a.defaults(), "height": 120.0, "width_0": 70.0, "depth_0": 45.0, "squareness": 2.0}
    m = a.build(p).mesh
    binary = preprocess.profile_curves({v: render_ortho(m, v, 0.5, 2.0).silhouette for v in ("front", "right")})
    cov = preprocess.profile_curves(dataset.render_silhouettes(m, ("front", "right"), coverage=True))
    cb, cc = preprocess.condition_profiles(binary), preprocess.condition_profiles(cov)
    body = slice(16, preprocess.PROFILE_SAMPLES - 16)  # the ends: base and top edges
    assert np.abs(cb[2:6, body]).max() < 0.6 and np.abs(cc[2:6, body]).max() < 0.6  # straight: no slope
    assert np.abs(cb[:2, body] - cc[:2, body]).max() < 0.01
