"""Fixtures: synthetic calibrated captures with exact silhouettes (see synth.py)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from tests.pipeline import synth

# 4 rings x 7 turntable positions = 28 views at 640x480, about the simulated CI rig.
N_TURNTABLE = 7


@pytest.fixture(scope="session")
def rig() -> dict:
    return synth.make_rig(n_turntable=N_TURNTABLE)


def _products() -> dict[str, trimesh.Trimesh]:
    cyl = synth.on_plate(trimesh.creation.cylinder(radius=32.0, height=140.0, sections=96))
    box = synth.on_plate(trimesh.creation.box((90.0, 50.0, 110.0)))
    return {"cylinder": cyl, "box": box}


@pytest.fixture(scope="session")
def products() -> dict[str, trimesh.Trimesh]:
    return _products()


@pytest.fixture(scope="session")
def mask_capture(tmp_path_factory, rig, products):
    """(capture folder, product-frame mesh, pose) for each product, masks-as-images (fast)."""
    out = {}
    for name, mesh in products.items():
        root = tmp_path_factory.mktemp(f"cap_{name}")
        m_rig, pose = synth.place(mesh, yaw_deg=27.0, dx=8.0, dy=-6.0)
        synth.write_capture(root, m_rig, rig, images=False)
        out[name] = (root, mesh, pose)
    return out
