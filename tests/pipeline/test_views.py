"""Orientation into the product frame and the six orthographic views."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

from pipeline.reconstruct import ReconstructConfig, load_capture, reconstruct_from_masks
from pipeline.views import (SIX_VIEWS, VIEW_AXES, ViewsConfig, boundary_error_px, make_views, render_ortho, shift_to_grid,
                            silhouette_iou as iou)
from pipeline.views.orient import product_pose
from pipeline.views.raster import coverage, rasterize
from tests.pipeline import synth


def test_silhouette_comparisons_measure_a_known_shift():
    a = np.zeros((60, 80), bool)
    a[10:50, 20:60] = True
    b = np.roll(a, 2, axis=1)  # the same square two pixels to the right
    assert iou(a, a) == 1.0
    assert iou(a, b) == pytest.approx(38 * 40 / (42 * 40))
    assert boundary_error_px(a, a) == 0.0
    # the left and right edges are 2 px off, the top and bottom rows lie on the other's edges
    assert boundary_error_px(a, b) == pytest.approx(1.0, abs=0.4)
    ea = {"origin_mm": [0.0, 0.0, 0.0], "right": [1.0, 0.0, 0.0], "down": [0.0, 0.0, -1.0], "mm_per_px": 0.5}
    eb = dict(ea, origin_mm=[1.0, 0.0, 0.0])  # b's grid starts 2 px further right
    assert (shift_to_grid(a, eb, ea, a.shape) == b).all()


def test_rasterizer_covers_pixel_centres_exactly():
    # A 10 x 6 px rectangle with corners off the pixel grid: centres inside are counted.
    V = np.array([[2.3, 1.2], [12.3, 1.2], [12.3, 7.2], [2.3, 7.2]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    m = coverage(V, F, (10, 16))
    assert m.sum() == 10 * 6 and m[2:8, 3:13].all()
    depth, fid = rasterize(V, np.array([1.0, 2.0, 3.0, 2.0]), F, (10, 16))
    assert np.isinf(depth[0, 0]) and fid[0, 0] == -1 and np.isfinite(depth[m]).all()


def _asymmetric_product() -> trimesh.Trimesh:
    body = trimesh.creation.box((80.0, 46.0, 100.0))
    body.apply_translation([0, 0, 50.0])
    spout = trimesh.creation.cylinder(radius=9.0, height=30.0, sections=48)
    spout.apply_translation([22.0, 0.0, 115.0])
    return trimesh.util.concatenate([body, spout])


def _reconstruct(tmp, rig, prod, yaw, dx, dy, voxel=1.0):
    m_rig, pose = synth.place(prod, yaw, dx, dy)
    synth.write_capture(tmp, m_rig, rig, images=False)
    cap = load_capture(tmp)
    masks = [cv2.imread(str(tmp / "truth" / "masks" / f"{v.name}.png"), 0) > 0 for v in cap.views]
    rec, _ = reconstruct_from_masks(cap.views, masks, cap.plate_diameter, ReconstructConfig(voxel_mm=voxel, tolerated_misses=0))
    return rec, m_rig, pose


def test_pose_recovers_yaw_and_offset_of_a_box():
    prod = synth.on_plate(trimesh.creation.box((90.0, 40.0, 60.0)))
    for yaw in (0.0, 33.0, 118.0, -71.0):
        m_rig, pose = synth.place(prod, yaw, 12.0, -7.0)
        est = product_pose(m_rig)
        # Long side along product X, centred where it was placed; 180 degrees is a symmetry.
        c = abs(est[:2, 0] @ pose[:2, 0])
        assert c > np.cos(np.radians(0.5))
        assert np.allclose(est[:2, 3], [12.0, -7.0], atol=0.3)
        assert np.allclose(est[:3, 2], [0, 0, 1])


def test_pose_turns_a_flat_crimp_to_the_front_when_the_outline_from_above_is_a_circle():
    import catalog
    from pipeline.views.orient import ISOTROPY, footprint

    a = catalog.get("030101")
    p = dict(a.schema.defaults())
    p.update(body_diameter=40.0, crimp_width=40.0, crimp_thickness=3.0)  # the crimp hides inside the body's circle
    prod = synth.on_plate(a.build(p).mesh)
    fp, _ = footprint(prod)
    ys, xs = np.nonzero(fp)
    ev = np.linalg.eigvalsh(np.cov(np.stack([xs, ys]).astype(float)))
    assert ev[1] < ISOTROPY * ev[0]  # the footprint alone gives no yaw
    for yaw in (0.0, 37.0, 101.0):
        m_rig, pose = synth.place(prod, yaw, 5.0, 3.0)
        est = product_pose(m_rig)
        # the crimp's plane (product X in the catalog) faces the front view again
        assert abs(est[:2, 0] @ pose[:2, 0]) > np.cos(np.radians(2.0)), yaw
    # a solid of revolution keeps the footprint's rectangle sides (any yaw is as good)
    cyl = synth.on_plate(trimesh.creation.cylinder(radius=25.0, height=90.0, sections=96))
    assert np.allclose(product_pose(cyl)[:3, 2], [0, 0, 1])


def test_front_view_is_the_same_at_any_yaw(tmp_path, rig):
    prod = synth.on_plate(_asymmetric_product())
    views = {}
    for yaw in (0.0, 141.0):
        rec, _, _ = _reconstruct(tmp_path / f"y{int(yaw)}", rig, prod, yaw, 9.0, -4.0)
        pose = product_pose(rec)
        m = rec.copy()
        m.apply_transform(np.linalg.inv(pose))
        views[yaw] = m
    # The side and top views differ a little more: the hull's tents over the box's faces
    # depend on where the cameras were relative to the product.
    for name, tol in (("front", 0.98), ("top", 0.96), ("right", 0.96)):
        a = render_ortho(views[0.0], name, 0.5)
        b = render_ortho(views[141.0], name, 0.5, origin_mm=a.origin_mm, size=a.silhouette.shape)
        assert iou(a.silhouette, b.silhouette) > tol, (name, iou(a.silhouette, b.silhouette))


@pytest.fixture(scope="module")
def job(tmp_path_factory, mask_capture):
    """A job folder whose reconstruct stage ran on the cylinder capture (exact masks)."""
    from pipeline.reconstruct import reconstruct

    root, mesh, pose = mask_capture["cylinder"]
    job = tmp_path_factory.mktemp("job")
    reconstruct(root, job, ReconstructConfig(voxel_mm=1.0, check_calibration=False, tolerated_misses=0))
    make_views(job)
    return job, mesh, pose


def test_views_stage_writes_metric_views(job):
    job, mesh, true_pose = job
    doc = json.loads((job / "views" / "views.json").read_text())
    assert doc["mm_per_px"] == 0.2 and set(doc["views"]) == set(VIEW_AXES)
    stage = json.loads((job / "views" / "stage.json").read_text())
    assert stage["config"]["mm_per_px"] == 0.2 and "render" in stage["timings_s"]
    pose = np.array(doc["pose_in_rig"])
    # Truth mesh in the estimated product frame, rendered on each view's own pixel grid.
    truth = mesh.copy()
    truth.apply_transform(np.linalg.inv(pose) @ true_pose)
    for name, e in doc["views"].items():
        sil = cv2.imread(str(job / "views" / e["silhouette"]), 0) > 0
        assert sil.shape == (e["height"], e["width"])
        ref = render_ortho(truth, name, e["mm_per_px"], origin_mm=np.array(e["origin_mm"]), size=sil.shape)
        # 28 views: the hull stands about 0.2 mm (1 px) proud of the cylinder on average.
        assert iou(sil, ref.silhouette) > 0.975, (name, iou(sil, ref.silhouette))
        assert boundary_error_px(sil, ref.silhouette) <= 1.5, name
        assert (job / "views" / e["color"]).is_file() if name in SIX_VIEWS else "color" not in e
    # The cylinder's diameter and height, read off the front view at the recorded scale.
    e = doc["views"]["front"]
    sil = cv2.imread(str(job / "views" / e["silhouette"]), 0) > 0
    cols = np.flatnonzero(sil.any(axis=0))
    rows = np.flatnonzero(sil.any(axis=1))
    assert abs((cols[-1] - cols[0] + 1) * 0.2 - 64.0) < 1.0
    # The flat top gets a roof: no view lies in its plane (lowest cameras 12 degrees up).
    assert 139.5 < (rows[-1] - rows[0] + 1) * 0.2 < 145.0
    # Pixel origin: the bottom row of the front view lies on z = 0.
    z_bottom = e["origin_mm"][2] + rows[-1] * 0.2 * e["down"][2]
    assert abs(z_bottom) < 0.5


# ------------------------------------------------------------------ simulated rig, truth masks

@pytest.fixture(scope="module")
def sim_views(tmp_path_factory):
    """A curved bottle captured on the ``ci`` rig at yaw 0 and at another yaw; each
    reconstructed from its truth masks (the exact visual hull) and taken through the views
    stage. {yaw: (job folder, truth mesh in the rig frame)}."""
    from pipeline.stage import open_stage
    from sim.capture import simulate_capture

    out = {}
    for yaw in (0.0, 137.0):
        root = tmp_path_factory.mktemp(f"sim_y{int(yaw)}")
        cap = simulate_capture(root / "capture", "050101", rig="ci", seed=3, yaw_deg=yaw, offset_mm=(6.0, -4.0),
                               depth=False)
        cap_ = load_capture(cap)
        masks = [cv2.imread(str(cap / "truth" / "masks" / f"{v.name}.png"), 0) > 0 for v in cap_.views]
        rec, _ = reconstruct_from_masks(cap_.views, masks, cap_.plate_diameter,
                                        ReconstructConfig(voxel_mm=0.5, tolerated_misses=0))
        job = root / "job"
        with open_stage(job, "reconstruct", inputs={"capture": str(cap)}, config=ReconstructConfig()) as st:
            rec.export(st.dir / "mesh.ply")
            st.outputs["mesh"] = "mesh.ply"
        make_views(job)
        out[yaw] = (job, trimesh.load(cap / "truth" / "mesh.ply", force="mesh"))
    return out


def _sil(job, name):
    doc = json.loads((job / "views" / "views.json").read_text())
    e = doc["views"][name]
    return cv2.imread(str(job / "views" / e["silhouette"]), 0) > 0, e, np.array(doc["pose_in_rig"])


def test_views_of_the_exact_hull_match_the_truth_silhouettes(sim_views):
    job, truth_rig = sim_views[0.0]
    for name in VIEW_AXES:
        sil, e, pose = _sil(job, name)
        truth = truth_rig.copy()
        truth.apply_transform(np.linalg.inv(pose))
        ref = render_ortho(truth, name, e["mm_per_px"], origin_mm=np.array(e["origin_mm"]), size=sil.shape).silhouette
        # front and rear: the hull of 25 views is within a pixel of the product; the sides and
        # the top carry the hull's tents between the cameras' rays (the reconstruction's, not
        # the views')
        tol = 0.99 if name in ("front", "rear") else 0.98
        assert iou(sil, ref) > tol, (name, iou(sil, ref))
        assert boundary_error_px(sil, ref) <= 1.0, (name, boundary_error_px(sil, ref))
        assert boundary_error_px(ref, sil) <= 1.0, name
        assert (job / "views" / e["color"]).is_file() if name in SIX_VIEWS else "color" not in e


def test_sim_product_at_another_yaw_gives_the_same_front_view(sim_views):
    (j0, _), (j1, _) = sim_views[0.0], sim_views[137.0]
    for name in ("front", "right", "top"):
        a, ea, _ = _sil(j0, name)
        b, eb, _ = _sil(j1, name)
        bb = shift_to_grid(b, eb, ea, a.shape)  # b on a's pixel grid, by its origin
        assert iou(a, bb) > 0.98, (name, iou(a, bb))


def test_views_of_an_empty_reconstruction_raise_a_clear_error(tmp_path):
    from pipeline.errors import StageInputError
    from pipeline.stage import open_stage

    job = tmp_path / "job"
    with open_stage(job, "reconstruct", inputs={"capture": str(tmp_path / "capture")}, config=ReconstructConfig()) as st:
        # a sliver: two triangles standing on edge, no footprint to stand on
        trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 0, 1], [1, 0, 1]], [[0, 1, 2], [1, 3, 2]]).export(st.dir / "mesh.ply")
        st.outputs["mesh"] = "mesh.ply"
    with pytest.raises(StageInputError, match="footprint"):
        make_views(job, ViewsConfig(color=False))
    assert not (job / "views").exists()
