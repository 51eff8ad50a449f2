"""Distance-field visual hull against exact silhouettes and the truth meshes."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from pipeline.reconstruct import ReconstructConfig, load_capture, reconstruct_from_masks
from pipeline.reconstruct.hull import bilinear, signed_distance_box, signed_distance_px
from tests.pipeline import synth


def _truth_masks(root, cap):
    return [cv2.imread(str(root / "truth" / "masks" / f"{v.name}.png"), cv2.IMREAD_GRAYSCALE) > 0 for v in cap.views]


def test_signed_distance_of_a_disc_is_subpixel():
    yy, xx = np.mgrid[0:200, 0:240]
    c, r = (120.3, 99.6), 40.7
    sd = signed_distance_px(((xx - c[0]) ** 2 + (yy - c[1]) ** 2) < r * r)
    a = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    for dr in (0.0, 1.0, -3.0):
        p = np.stack([c[0] + (r + dr) * np.cos(a), c[1] + (r + dr) * np.sin(a)], 1).astype(np.float32)
        v = bilinear(sd, p, -1e4)
        # Sub-pixel at the boundary (where the surface is placed), within a pixel elsewhere.
        assert abs(v.mean() + dr) < (0.05 if dr == 0 else 0.3)
        assert v.std() < 0.25


def test_distance_box_is_the_full_map_cropped():
    yy, xx = np.mgrid[0:480, 640:0:-1]
    mask = ((xx - 300.5) ** 2 / 60.0**2 + (yy - 200.2) ** 2 / 35.0**2) < 1.0
    box, x0, y0 = signed_distance_box(mask, margin=40)
    full = signed_distance_px(mask, margin=None)
    assert (x0, y0) == (np.nonzero(mask.any(axis=0))[0][0] - 40, np.nonzero(mask.any(axis=1))[0][0] - 40)
    crop = full[y0:y0 + box.shape[0], x0:x0 + box.shape[1]]
    assert np.allclose(box, np.maximum(crop, -40.0))
    # The full-size map puts -margin around the box.
    pasted = signed_distance_px(mask, margin=40)
    assert pasted.shape == mask.shape and pasted[0, 0] == -40.0
    assert np.allclose(pasted[y0:y0 + box.shape[0], x0:x0 + box.shape[1]], box)


@pytest.fixture(scope="module")
def hulls(mask_capture):
    cfg = ReconstructConfig(tolerated_misses=0)  # exact masks: the exact visual hull
    out = {}
    for name, (root, mesh, pose) in mask_capture.items():
        cap = load_capture(root)
        masks = _truth_masks(root, cap)
        rec, grid = reconstruct_from_masks(cap.views, masks, cap.plate_diameter, cfg)
        truth = mesh.copy()
        truth.apply_transform(pose)
        out[name] = (cap, masks, rec, truth)
    return out


# Method error of a 28-view visual hull (this rig): the cylinder's top rim and the box's
# vertical edges and top face are where no view is tangent; the figures bound what it gives.
@pytest.mark.parametrize("name, mean_tol, p95_tol", [("cylinder", 0.3, 1.3), ("box", 1.0, 3.0)])
def test_hull_against_truth_mesh(hulls, name, mean_tol, p95_tol):
    _, _, rec, truth = hulls[name]
    assert rec.is_watertight
    assert rec.volume > 0  # normals outward
    d = synth.surface_distance(rec, truth)
    assert d.mean() < mean_tol and np.percentile(d, 95) < p95_tol, (d.mean(), np.percentile(d, 95))
    back = synth.surface_distance(truth, rec)
    assert back.mean() < mean_tol, back.mean()
    # A visual hull holds the product: a truth point is at most a fraction of a voxel outside.
    assert rec.volume > truth.volume * 0.995


def test_a_view_the_product_runs_off_does_not_carve_beyond_its_edge(hulls, mask_capture):
    """A product taller than some cameras' frames (a large pouch) runs off the top edge of their
    images: a point projecting beyond that edge is not carved by those views, so the hull keeps
    the top the other views see (carving it there cut a 286 mm pouch's top corners by 28 mm)."""
    import dataclasses

    from pipeline.reconstruct.hull import edges_cut_off

    cap, masks, rec, truth = hulls["box"]
    # crop the four views that see the product highest so its top runs off their images' top edge
    tops = [int(np.nonzero(m.any(axis=1))[0][0]) for m in masks]
    bottoms = [int(np.nonzero(m.any(axis=1))[0][-1]) for m in masks]
    views, cropped = list(cap.views), list(masks)
    for i in sorted(range(len(masks)), key=lambda i: tops[i])[:4]:
        cut = tops[i] + (bottoms[i] - tops[i]) // 4  # a quarter of the product above the edge
        K = cap.views[i].K.copy()
        K[1, 2] -= cut
        views[i] = dataclasses.replace(cap.views[i], K=K, height=cap.views[i].height - cut)
        cropped[i] = masks[i][cut:]
        assert edges_cut_off(cropped[i]) == (False, False, True, False)
    cfg = ReconstructConfig(tolerated_misses=0)
    got, _ = reconstruct_from_masks(views, cropped, cap.plate_diameter, cfg)
    # the top is kept: the cropped views' silhouettes say nothing above their edge
    assert abs(got.bounds[1][2] - rec.bounds[1][2]) < 0.3, (got.bounds, rec.bounds)
    d = synth.surface_distance(got, truth)
    assert d.mean() < 1.0 and np.percentile(d, 95) < 3.0
    assert got.volume > truth.volume * 0.995


def test_hull_against_ideal_hull(tmp_path, rig):
    """Implementation error: 0.5 mm carving against the same silhouettes carved at 0.25 mm."""
    prod = synth.on_plate(trimesh.creation.capsule(height=40.0, radius=18.0, count=[48, 24]))
    m_rig, _ = synth.place(prod, 10.0, 5.0, 3.0)
    synth.write_capture(tmp_path, m_rig, rig, images=False)
    cap = load_capture(tmp_path)
    masks = _truth_masks(tmp_path, cap)
    rec, _ = reconstruct_from_masks(cap.views, masks, cap.plate_diameter, ReconstructConfig(tolerated_misses=0))
    fine, _ = reconstruct_from_masks(cap.views, masks, cap.plate_diameter, ReconstructConfig(voxel_mm=0.25, tolerated_misses=0))
    d = synth.surface_distance(rec, fine)
    assert d.mean() < 0.1 and np.percentile(d, 95) < 0.3, (d.mean(), np.percentile(d, 95))


def test_base_is_flat_on_the_plate(hulls):
    _, _, rec, _ = hulls["box"]
    assert abs(rec.bounds[0][2]) < 0.05
