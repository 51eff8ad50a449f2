from __future__ import annotations

import numpy as np
import pytest

from training import dataset


@pytest.fixture(scope="session")
def fresh_products():
    """One product per first-level class and four not catalogable, from a seed no model was trained on,
    rendered as the views stage renders them (tilted by up to 3 degrees)."""
    specs = dataset.plan(424242, 1, 4)
    out = []
    for s in specs:
        mesh = dataset.build_mesh(s)
        m = dataset.tilt(mesh, np.random.default_rng(s.seed), 3.0)
        out.append((s, dataset.render_silhouettes(m)))
    return out
