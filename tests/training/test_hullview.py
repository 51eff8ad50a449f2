"""The visual hull's top view as the training set draws it (`training.hullview`)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from pipeline.classify import preprocess, section
from training import dataset, hullview


def _area(poly: np.ndarray) -> float:
    return float(cv2.contourArea(np.asarray(poly, np.float32)))


def test_wedges_of_far_cameras_on_the_diagonals_make_a_square_a_diamond():
    # tangent lines at 45 degrees through a square's corners meet in |x| + |y| = 2: twice its area
    sq = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    far = 1e6 * np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], float) / np.sqrt(2)
    poly = hullview.visual_hull_2d(sq, far)
    assert _area(poly) == pytest.approx(8.0, rel=1e-4)
    assert np.abs(poly).sum(axis=1).max() == pytest.approx(2.0, abs=1e-4)
    # cameras along the faces' directions see it edge-on: the square itself
    axes = 1e6 * np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], float)
    assert _area(hullview.visual_hull_2d(sq, axes)) == pytest.approx(4.0, rel=1e-4)


def test_the_hull_holds_the_outline_whatever_the_cameras():
    rng = np.random.default_rng(3)
    for _ in range(20):
        pts = rng.normal(0, 30, (40, 2))
        ang = rng.uniform(0, 2 * np.pi, 12)
        cams = np.stack([np.cos(ang), np.sin(ang)], 1) * rng.uniform(300, 900, (12, 1))
        poly = hullview.visual_hull_2d(pts, cams)
        inside = [cv2.pointPolygonTest(poly.astype(np.float32), (float(x), float(y)), True) for x, y in pts]
        assert min(inside) > -1e-3
        assert _area(poly) >= _area(cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2)) - 1e-3


def test_a_box_on_the_rigs_carries_tents_on_its_sides():
    # 160 x 70 mm: the long sides are edge-on to no camera of a ring 0.7 m away (perspective), so
    # their wedges meet a few mm out; the coarser ci rig leaves bigger tents at some yaws
    box = trimesh.creation.box((160.0, 70.0, 200.0))
    box.apply_translation([0, 0, 100])
    grown = {}
    for rig in hullview.RIGS:
        for yaw in np.radians([0.0, 2.5, 5.0, 7.5, 10.0]):
            o = hullview.outline(box.vertices, rig, float(yaw), np.zeros(2))
            r = _area(o.polygon) / (160 * 70)
            assert 1.0 < r < 1.2
            grown.setdefault(rig, []).append(r)
            assert o.top_xy is not None and o.grow == pytest.approx(810 / 610, rel=0.02)
    assert max(grown["ci"]) > max(grown["default"])


def test_hull_views_grow_the_top_and_bottom_only_and_mirror_each_other():
    a = __import__("catalog").get("020101")
    mesh = dataset.posed(a.build(None).mesh)
    o = hullview.outline(mesh.vertices, "ci", 0.3, np.array([5.0, -4.0]))
    exact = dataset.render_posed(mesh, mm_per_px=1.0)
    hull = dataset.render_posed(mesh, mm_per_px=1.0, hull=o)
    for v in ("front", "right"):
        assert np.array_equal(exact[v], hull[v])
    for v in ("top", "bottom"):
        assert hull[v].sum() > exact[v].sum() + 40  # pixels of 1 mm: tents along the sides
    # the top and bottom views of one solid mirror each other: so do the hull's
    assert abs(int(hull["top"].sum()) - int(hull["bottom"].sum())) <= 0.01 * hull["top"].sum()


def test_the_top_camera_keeps_an_opening_of_the_outline():
    # a ring (a handle's opening seen from above): the ring cameras' wedges fill it, the top
    # camera sees through it
    ring = trimesh.creation.annulus(r_min=30.0, r_max=45.0, height=40.0)
    ring.apply_translation([0, 0, 20])
    o = hullview.outline(ring.vertices, "default", 0.0, np.zeros(2))
    top = dataset.fill_silhouette(ring, "top", 1.0, 2.0, hull=o)
    h, w = top.shape
    assert not top[h // 2, w // 2]  # the opening stays open
    assert top.sum() >= dataset.fill_silhouette(ring, "top", 1.0, 2.0).sum()


def test_hull_share_draws_from_its_own_stream():
    spec = dataset.ProductSpec(0, "020101", "catalog", 4242)
    plain = dataset.render_product(spec, 2, hull_share=0.0, support=True)
    hulls = dataset.render_product(spec, 2, hull_share=1.0, support=True)
    for p, q in zip(plain, hulls):
        for v in ("front", "right"):  # the same tilt (the canvases' common scale may follow the top view's)
            a, b = p["canvases"][v] > 0, q["canvases"][v] > 0
            assert (a & b).sum() / (a | b).sum() > 0.95
        # the outline's widths (its support function's origin is the pixel grid's, which the hull moves)
        wp, wq = (r["support"] + np.roll(r["support"], -len(r["support"]) // 2) for r in (p, q))
        assert (wq >= wp - 1.0).all() and (wq - wp).max() > 2.0
    assert dataset.hull_outline(spec, dataset.posed(dataset.build_mesh(spec)), 0, 0.0) is None


def _carved_from_truth(tmp_path, mesh: trimesh.Trimesh, yaw: float, off: tuple[float, float]) -> trimesh.Trimesh:
    """`mesh` captured by the simulated ci rig (placed at `yaw` degrees and `off` mm), its hull carved
    from the capture's truth masks."""
    from pipeline.reconstruct import ReconstructConfig, carve_hull, load_capture, mesh_hull
    from sim.capture import simulate_capture

    mesh.export(tmp_path / "product.ply")
    simulate_capture(tmp_path / "cap", tmp_path / "product.ply", rig="ci", seed=5, depth=False, yaw_deg=yaw,
                     offset_mm=off)
    cap = load_capture(tmp_path / "cap")
    masks = [cv2.imread(str(tmp_path / "cap" / "truth" / "masks" / f"{v.name}.png"), 0) > 0 for v in cap.views]
    cfg = ReconstructConfig(tolerated_misses=0)
    return mesh_hull(carve_hull(cap.views, masks, cap.plate_diameter, cfg), cfg)


def test_the_emulated_top_view_follows_a_carved_hull(tmp_path):
    """A sharp box captured by the simulated ci rig and carved from its truth masks: the
    emulation's top outline lies closer to the carved hull's than the exact box's does."""
    box = trimesh.creation.box((150.0, 64.0, 120.0))
    box.apply_translation([0, 0, 60])
    yaw, off = 11.0, (6.0, -9.0)
    hull = _carved_from_truth(tmp_path, box, yaw, off)
    # into the box's own frame (the placement: a turn by yaw about z, then the offset)
    c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = off
    hull.apply_transform(np.linalg.inv(T))
    em = hullview.outline(box.vertices, "ci", np.radians(yaw), np.array(off))

    def width(sil: np.ndarray) -> np.ndarray:
        h = section.support_function(sil, 0.5)
        return h + np.roll(h, -len(h) // 2)

    w_hull = width(dataset.fill_silhouette(hull, "top", 0.5, 1.0))
    w_exact = width(dataset.fill_silhouette(box, "top", 0.5, 1.0))
    w_em = width(dataset.fill_silhouette(box, "top", 0.5, 1.0, hull=em))

    def rms(a: np.ndarray) -> float:
        d = a - w_hull
        return float(np.sqrt(np.mean((d - d.mean()) ** 2)))

    assert rms(w_exact) > 2.0  # pixels of 0.2 mm: the carved hull's tents are real
    assert rms(w_em) < 0.5 * rms(w_exact)


def _cylinder(radius: float, height: float) -> trimesh.Trimesh:
    cyl = trimesh.creation.cylinder(radius=radius, height=height, sections=96)
    cyl.apply_translation([0, 0, height / 2])
    return cyl


def _curves(mesh: trimesh.Trimesh) -> np.ndarray:
    return preprocess.profile_curves(dataset.render_silhouettes(mesh, ("front", "right"), mm_per_px=0.2))


def test_hull_profile_roofs_tall_products_only_and_keeps_the_rest():
    nv = len(preprocess.PROFILE_VIEWS)
    tall, wide = _curves(_cylinder(30.0, 120.0)), _curves(_cylinder(60.0, 40.0))
    assert np.array_equal(dataset.hull_profile(tall, np.random.default_rng(0), 0.0), tall)
    roofs = 0
    for s in range(30):
        p = dataset.hull_profile(tall, np.random.default_rng(s), 1.0)
        w, w0 = p[:nv], tall[:nv]
        k = np.max(w0) / np.max(w[:, 8:])  # 1 + the roof's height, the product's height being 1
        assert 1.0 <= k <= 1 + dataset.HULL_ROOF * w0[:, -6:-2].mean(axis=1).min() / 2 + 1e-3
        roofs += k > 1.001
        # below the roof the widths are the cylinder's, rescaled; the top narrows to a ridge
        assert np.allclose(w[:, 8:100] * k, w0[:, 8:100], atol=2e-3)
        assert (w[:, -1] <= w[:, -20] + 1e-6).all()
        # the base's lowest samples narrower by at most HULL_BASE
        assert (w[:, :3] * k >= w0[:, :3] * (1 - dataset.HULL_BASE) - 1e-4).all()
        q = dataset.hull_profile(wide, np.random.default_rng(s), 1.0)
        assert np.array_equal(q[:, 3:], wide[:, 3:])  # its width is its largest extent: no roof
    assert roofs >= 25  # a roof of at least 0.1% of the height (the height is drawn from 0)


def test_hull_profile_brings_exact_curves_towards_a_carved_hulls(tmp_path):
    """A flat-topped cylinder captured by the simulated ci rig, carved from its truth masks: no
    camera lies in the top's plane, so the hull carries a roof; the exact curves given
    `hull_profile`'s roof and base lie closer to the hull's curves most of the time."""
    cyl = _cylinder(30.0, 120.0)
    hull = _carved_from_truth(tmp_path, cyl, 0.0, (0.0, 0.0))
    assert hull.bounds[1, 2] > 121.0  # a roof over 1 mm
    nv = len(preprocess.PROFILE_VIEWS)
    ph, pe = _curves(hull), _curves(cyl)

    def dist(p: np.ndarray) -> float:
        return float(np.abs(p[:nv] - ph[:nv]).mean())

    d = np.array([dist(dataset.hull_profile(pe, np.random.default_rng(s), 1.0)) for s in range(40)])
    assert dist(pe) > 0.012
    assert np.median(d) < 0.6 * dist(pe) and np.mean(d < dist(pe)) >= 0.6
