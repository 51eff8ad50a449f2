"""The reconstruct stage on a rendered capture from the simulated rig (CI preset, 25 views)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from pipeline.reconstruct import ReconstructConfig, load_capture, reconstruct, reconstruct_from_masks
from sim.capture import simulate_capture
from tests.pipeline import synth
from tests.sim.conftest import REAL_SCANS


@pytest.fixture(scope="module")
def sim_capture(tmp_path_factory):
    root = tmp_path_factory.mktemp("simcap")
    simulate_capture(root, REAL_SCANS / "YcbTomatoSoupCan.ply", rig="ci", seed=3, depth=False)
    return root


def test_hull_from_truth_masks_of_a_rendered_capture(sim_capture):
    cap = load_capture(sim_capture)
    masks = [cv2.imread(str(sim_capture / "truth" / "masks" / f"{v.name}.png"), 0) > 0 for v in cap.views]
    rec, _ = reconstruct_from_masks(cap.views, masks, cap.plate_diameter, ReconstructConfig(tolerated_misses=0))
    truth = trimesh.load(sim_capture / "truth" / "mesh.ply", force="mesh")
    d = synth.surface_distance(rec, truth)
    # A can: its sunken lid is a recess no silhouette sees, the rest is within a fraction of a mm.
    # Measured: median 0.23 mm, mean 1.09 mm (the lid recess dominates the mean).
    assert np.median(d) < 0.3 and d.mean() < 1.5, (np.median(d), d.mean())


def test_stage_on_a_rendered_capture(sim_capture, tmp_path):
    out = reconstruct(sim_capture, tmp_path / "job", ReconstructConfig(voxel_mm=1.0))
    assert out["results"]["calibration"]["moved"] == []
    assert out["results"]["mesh"]["watertight"]
    assert (tmp_path / "job" / "reconstruct" / "masks").is_dir()
