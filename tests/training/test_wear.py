"""Worn boxes in the training set (`training.wear`, `dataset.build_mesh(box_wear=)`)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from catalog.params import visible_mm
from training import dataset, wear


def _box(w: float, d: float, h: float) -> trimesh.Trimesh:
    m = trimesh.creation.box((w, d, h))
    m.apply_translation([0, 0, h / 2])
    return m


def _half_widths(m: trimesh.Trimesh, axis: int, zs: np.ndarray) -> np.ndarray:
    """(len(zs), 2) the section's extent along `axis` (-, +) at heights zs: the mesh's horizontal
    slices."""
    out = []
    for z in zs:
        sec = m.section(plane_origin=[0, 0, z], plane_normal=[0, 0, 1])
        v = np.asarray(sec.vertices)[:, axis]
        out.append((-v.min(), v.max()))
    return np.array(out)


def test_a_worn_box_stays_a_closed_solid_on_the_plate():
    rng = np.random.default_rng(0)
    for strong in (False, True):
        m = wear.worn_box(_box(160, 60, 210), rng, strong)
        assert m.is_watertight and m.is_volume
        assert m.bounds[0, 2] == pytest.approx(0.0, abs=1e-9)
        assert m.volume == pytest.approx(160 * 60 * 210, rel=0.12)


def test_mild_wear_keeps_every_side_within_the_least_visible_feature():
    w, d, h = 160.0, 60.0, 210.0
    v = visible_mm(h)  # 4.2 mm: a taper, bulge or lid of another box archetype moves a side by at least this
    zs = np.linspace(0.05, 0.95, 19) * h  # between the rims
    worst = 0.0
    for seed in range(6):
        m = wear.worn_box(_box(w, d, h), np.random.default_rng(seed), strong=False)
        for axis, half in ((0, w / 2), (1, d / 2)):
            dev = np.abs(_half_widths(m, axis, zs) - half)
            worst = max(worst, float(dev.max()))
    # a face's move and its bow, each at most MILD x the visible size
    assert 0.1 < worst <= 2 * wear.MILD * v + 1e-6
    assert worst < v


def test_strong_wear_changes_a_bulging_cartons_profile_by_more_than_the_visible_size():
    w, d, h = 160.0, 60.0, 210.0
    zs = np.linspace(0.05, 0.95, 19) * h
    devs = []
    for seed in range(8):
        m = wear.worn_box(_box(w, d, h), np.random.default_rng(seed), strong=True)
        hw = _half_widths(m, 1, zs)
        # the side view's outline against a straight line through its ends: a smooth bow, S or taper
        line = hw[0] + (hw[-1] - hw[0]) * ((zs - zs[0]) / (zs[-1] - zs[0]))[:, None]
        devs.append(float(np.abs(hw - line).max()))
        # within the deformation's bounds: face move and bow, each a share of the smaller side
        assert np.abs(hw - d / 2).max() <= (wear.STRONG_FACE + wear.STRONG_BULGE) * d + 1e-6
    assert max(devs) > visible_mm(h)
    assert np.median(devs) > 1.0


def test_the_rims_are_rounded():
    h = 100.0
    m = wear.worn_box(_box(80, 50, h), np.random.default_rng(4), strong=False)
    mid = _half_widths(m, 0, np.array([h / 2]))[0]
    top = _half_widths(m, 0, np.array([h - 0.05]))[0]
    # a quarter circle of radius r: 0.05 mm below the top it is inset by nearly r
    assert (mid - top).min() > 0.3


def test_build_mesh_wears_boxes_only_and_keeps_every_other_draw():
    code_specs = [dataset.ProductSpec(i, c, "catalog", 900 + i) for i, c in enumerate(["040201", "050102", "030101"])]
    for s in code_specs:
        a, b = dataset.build_mesh(s), dataset.build_mesh(s, box_wear=1.0)
        assert np.array_equal(a.vertices, b.vertices)
    neg = dataset.ProductSpec(0, None, "blob", 5)
    assert np.array_equal(dataset.build_mesh(neg).vertices, dataset.build_mesh(neg, 1.0).vertices)
    boxes = [dataset.ProductSpec(i, "020101" if i % 2 else "020201", "catalog", 4000 + i) for i in range(40)]
    worn = 0
    for s in boxes:
        a, b = dataset.build_mesh(s), dataset.build_mesh(s, box_wear=0.5)
        assert np.allclose(a.extents, b.extents, rtol=0.25)
        worn += len(a.vertices) != len(b.vertices)
        # deterministic: the same spec wears the same way
        assert np.array_equal(b.vertices, dataset.build_mesh(s, box_wear=0.5).vertices)
    assert 10 <= worn <= 30


def test_worn_box_rejects_a_flat_mesh():
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], process=False)
    with pytest.raises(ValueError, match="solid mesh"):
        wear.worn_box(flat, np.random.default_rng(0), strong=True)
