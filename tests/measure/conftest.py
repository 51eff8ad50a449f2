"""Synthetic ground truth: catalog products at known parameters, their orthographic views
rendered in the product frame at 0.2 mm/px by the views stage's renderer."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest


def make_job(tmp: Path, code: str, params: dict | None = None, rotational: bool = False, seed: int | None = None):
    """(job folder with views/, true parameters, true mesh)."""
    import catalog
    from pipeline.measure.synthetic import write_views

    a = catalog.get(code)
    if params is None:
        params = a.sample(np.random.default_rng(seed), rotational=rotational) if seed is not None else a.resolve(None, rotational)
    m = a.build(params, rotational=rotational)
    write_views(m.mesh, tmp / "views")
    return tmp, dict(m.params), m.mesh


@pytest.fixture
def job_factory(tmp_path):
    counter = iter(range(1000))

    def make(code, params=None, rotational=False, seed=None):
        d = tmp_path / f"job{next(counter)}"
        d.mkdir()
        return make_job(d, code, params, rotational, seed)

    return make
