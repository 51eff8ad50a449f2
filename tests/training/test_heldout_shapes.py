"""The held-out not-catalogable kinds (`training.heldout_shapes`): real products on the plate,
reproducible, and never drawn by the training's negative class."""
from __future__ import annotations

import numpy as np
import pytest

from training import heldout_shapes as H
from training import shapes


def test_held_out_kinds_are_not_training_kinds():
    assert not set(H.HELD_OUT_KINDS) & set(shapes.KINDS)
    assert set(H.BUILDERS) == set(H.HELD_OUT_KINDS)
    rng = np.random.default_rng(0)
    assert {shapes.negative(rng)[0] for _ in range(200)} <= set(shapes.KINDS)
    with pytest.raises(KeyError, match="mug"):
        shapes.negative(rng, "mug")
    with pytest.raises(KeyError, match="expected one of mug, toy_car"):
        H.held_out(rng, "blob")


@pytest.mark.parametrize("kind", H.HELD_OUT_KINDS)
def test_each_held_out_kind_stands_on_the_plate_at_a_products_size(kind):
    for i in range(3):
        m = H.held_out(np.random.default_rng([7, i]), kind)
        lo, hi = m.bounds
        assert abs(lo[2]) < 1e-6 and abs(lo[0] + hi[0]) < 1e-6 and abs(lo[1] + hi[1]) < 1e-6
        assert 30 < m.extents.max() < 320 and m.extents.min() > 15, m.extents
        assert m.area > 0 and np.isfinite(m.vertices).all()
        again = H.held_out(np.random.default_rng([7, i]), kind)
        assert np.array_equal(again.vertices, m.vertices)
    star = H.held_out(np.random.default_rng(1), "star")
    assert star.is_watertight
