"""Training-set generation: splits, negatives, standardisation and augmentation."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.classify import dataset, labels, preprocess, shapes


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
