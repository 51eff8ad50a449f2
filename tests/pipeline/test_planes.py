"""The roof over a flat top: found by a plane sweep over the images, cut, and left alone on
domes, plain tops and cuts that a silhouette would show."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from pipeline.reconstruct import ReconstructConfig, carve_hull, clip_roof, load_capture, mesh_hull, read_images, reconstruct
from pipeline.reconstruct.planes import clip_above, clip_loss_mm, find_top_plane, silhouette_top
from sim import capture as simcap
from sim.products import Appearance
from tests.pipeline import synth

EXACT = ReconstructConfig(tolerated_misses=0)

PRODUCTS = {
    # A wide, short flat-topped bottle: every camera of the CI rig looks down on its top.
    "flat": ("040101", {"width_0": 110.0, "depth_0": 80.0, "height": 70.0}, None),
    "dome": ("040103", {"width_0": 110.0, "depth_0": 80.0, "height": 90.0, "dome_height": 20.0}, None),
    # A top of more than 32,767 plane points (OpenCV's remap takes fewer rows than that).
    "wide": ("020101", {"width": 300.0, "depth": 200.0, "height": 60.0}, None),
    # The same flat top in one plain colour: nothing for the views to agree on.
    "plain": ("040101", {"width_0": 110.0, "depth_0": 80.0, "height": 70.0}, Appearance("matte", (0.62, 0.35, 0.30), 0.8)),
}


@pytest.fixture(scope="module")
def carved(tmp_path_factory):
    out = {}
    for name, (code, params, look) in PRODUCTS.items():
        root = tmp_path_factory.mktemp(f"top_{name}")
        simcap.simulate_capture(root, code, rig="ci", seed=3, params=params, appearance=look, depth=False)
        cap = load_capture(root)
        masks = [cv2.imread(str(root / "truth" / "masks" / f"{v.name}.png"), cv2.IMREAD_GRAYSCALE) > 0 for v in cap.views]
        grid = carve_hull(cap.views, masks, cap.plate_diameter, EXACT)
        truth = trimesh.load(root / "truth" / "mesh.ply", force="mesh")
        out[name] = (root, cap, read_images(cap.views), grid, truth)
    return out


def test_a_flat_top_is_found_at_its_height(carved):
    _, cap, images, grid, truth = carved["flat"]
    top = find_top_plane(grid, cap.views, images)
    assert top.found, top.reason
    assert abs(top.height_mm - truth.bounds[1][2]) < 0.15, (top.height_mm, truth.bounds[1][2])
    # The hull stood a roof of several mm over it.
    assert top.hull_top_mm - top.height_mm > 4.0


def test_cutting_the_roof_brings_the_hull_onto_the_product(carved):
    _, cap, images, grid, truth = carved["flat"]
    before = mesh_hull(grid, EXACT)
    cut, rep = clip_roof(grid, cap.views, images, EXACT)
    after = mesh_hull(cut, EXACT)
    assert rep["found"] and rep["silhouette_loss_mm"] < 0.2, rep
    assert after.is_watertight and after.volume > 0
    assert abs(after.bounds[1][2] - truth.bounds[1][2]) < 0.2
    d0, d1 = synth.surface_distance(before, truth), synth.surface_distance(after, truth)
    assert d1.mean() < 0.6 * d0.mean(), (d0.mean(), d1.mean())
    # Still a visual hull below the plane: it holds the product.
    assert after.volume > truth.volume * 0.995


def test_a_wide_top_is_swept(carved):
    """Some 50,000 plane points per height: the sweep samples them all and peaks at the top
    (on this rig's 640-pixel views the box's print agrees over +-2 mm, a maximum too broad
    to be taken for a flat top, which only keeps the roof)."""
    _, cap, images, grid, truth = carved["wide"]
    top = find_top_plane(grid, cap.views, images)
    assert top.points > 40000
    best_h, best_s = max(top.curve, key=lambda c: c[1])
    assert abs(best_h - truth.bounds[1][2]) < 0.6 and best_s > 0.9, top.curve
    assert top.found or "no clear maximum" in top.reason


def test_a_dome_is_not_cut(carved):
    _, cap, images, grid, _ = carved["dome"]
    cut, rep = clip_roof(grid, cap.views, images, EXACT)
    assert not rep["found"], rep
    assert cut is grid


def test_a_plain_top_gives_no_plane(carved):
    _, cap, images, grid, _ = carved["plain"]
    top = find_top_plane(grid, cap.views, images)
    assert not top.found
    assert "agree" in top.reason or "maximum" in top.reason


def test_a_cut_below_the_top_shows_in_the_silhouettes(carved):
    _, cap, _, grid, truth = carved["flat"]
    z = truth.bounds[1][2]
    assert clip_loss_mm(grid, cap.views, z) < 0.2
    assert clip_loss_mm(grid, cap.views, z - 3.0) > 1.0


def test_clip_above_is_the_minimum_with_the_plane(carved):
    grid = carved["flat"][3]
    cut = clip_above(grid, 50.0)
    z = grid.origin[2] + np.arange(grid.values.shape[2]) * grid.spacing
    assert np.all(cut.values[:, :, z > 50.5] < 0)
    below = z < 48.0
    assert np.array_equal(cut.values[:, :, below], grid.values[:, :, below])


def test_the_stage_cuts_the_roof_and_reports_it(carved, tmp_path):
    root, _, _, _, truth = carved["flat"]
    res = reconstruct(root, tmp_path / "job")
    top = res["results"]["top_plane"]
    assert top["found"], top
    assert abs(top["height_mm"] - truth.bounds[1][2]) < 0.3
    assert "top_plane" in res["timings_s"]
    mesh = trimesh.load(tmp_path / "job" / "reconstruct" / "mesh.ply", force="mesh")
    assert mesh.bounds[1][2] < truth.bounds[1][2] + 0.4
    off = reconstruct(root, tmp_path / "job2", ReconstructConfig(clip_top=False))
    assert "top_plane" not in off["results"]
    assert off["results"]["mesh"]["bounds_mm"][1][2] > truth.bounds[1][2] + 4.0


def test_a_plain_top_is_cut_where_the_silhouettes_allow_when_asked(carved):
    """A plain flat top gives the plane sweep nothing; with `clip_silhouettes` the roof is cut at
    the lowest height no low view's silhouette notices, within about a voxel of the top."""
    _, cap, images, grid, truth = carved["plain"]
    z = float(truth.bounds[1][2])
    kept, rep = clip_roof(grid, cap.views, images, EXACT)
    assert not rep["found"] and kept is grid  # off by default: a dome's cap would be cut as well
    cut, rep = clip_roof(grid, cap.views, images, ReconstructConfig(tolerated_misses=0, clip_silhouettes=True))
    assert rep["found"] and rep["method"] == "silhouettes", rep
    assert rep["hull_top_mm"] - z > 4.0  # the roof the ci rig leaves over a 110 x 80 mm top
    assert abs(rep["height_mm"] - z) <= 1.0 + 1e-6
    top = mesh_hull(cut, EXACT).bounds[1][2]
    assert abs(top - z) <= 1.0 + 1e-6
    # what the silhouettes allow is a flat cut: the dome of the same size loses its cap too
    _, capd, imagesd, gridd, truthd = carved["dome"]
    _, repd = clip_roof(gridd, capd.views, imagesd, ReconstructConfig(tolerated_misses=0, clip_silhouettes=True))
    assert repd["found"] and truthd.bounds[1][2] - repd["height_mm"] > 1.0


def test_silhouette_top_stops_at_a_flat_top(carved):
    # the search stops within a voxel of a flat top (with a roof the images also find): 3 mm down is noticed
    _, cap, _, grid, truth = carved["flat"]
    z = float(truth.bounds[1][2])
    cut, loss = silhouette_top(grid, cap.views)
    assert cut >= z - 1.0 - 1e-6 and loss <= 0.1
    assert clip_loss_mm(grid, cap.views, z - 3.0) > 1.0
