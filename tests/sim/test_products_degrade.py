"""Products (mesh files, catalog, appearances) and the degradation options."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

import catalog
from sim.degrade import Degradations, apply_sensor, exposure_gain
from sim.errors import ProductError, RigError, SimError
from sim.products import APPEARANCE_KINDS, from_archetype, from_mesh_file, from_trimesh, make_appearance, texture_layout
from sim.render import build_scene, fill_small_holes, view_noise_seed
from sim.rig import rig_preset


@pytest.fixture(scope="module")
def small_rig():
    return rig_preset("ci", width=320, height=240)


@pytest.fixture(scope="module")
def can():
    return from_trimesh(trimesh.creation.cylinder(radius=35.0, height=120.0, sections=48), "can")


def test_mesh_files_in_every_format(tmp_path):
    box = trimesh.creation.box((60.0, 160.0, 210.0))
    box.apply_translation([30.0, -5.0, 300.0])  # off centre and floating: gets rested and centred
    for ext in ("ply", "obj", "stl"):
        box.export(str(tmp_path / f"box.{ext}"))
        p = from_mesh_file(tmp_path / f"box.{ext}")
        assert np.allclose(p.mesh.extents, [60, 160, 210], atol=1e-6), ext
        assert np.allclose(p.mesh.bounds[0], [-30, -80, 0], atol=1e-6), ext
        assert p.archetype is None and p.source.endswith(f"box.{ext}")
    # GLB is glTF: metres, Y up
    gl = trimesh.creation.box((0.060, 0.210, 0.160))  # x, y (up), z (toward the viewer = -Y product)
    gl.export(str(tmp_path / "box.glb"))
    p = from_mesh_file(tmp_path / "box.glb")
    assert np.allclose(p.mesh.extents, [60, 160, 210], atol=1e-4)


def test_mesh_file_errors(tmp_path):
    with pytest.raises(ProductError, match="does not exist"):
        from_mesh_file(tmp_path / "missing.ply")
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(ProductError, match="unsupported type '.txt'"):
        from_mesh_file(tmp_path / "x.txt")
    trimesh.creation.box((0.06, 0.16, 0.21)).export(str(tmp_path / "metres.stl"))
    with pytest.raises(ProductError, match="is the mesh in metres"):
        from_mesh_file(tmp_path / "metres.stl")
    (tmp_path / "broken.ply").write_text("ply\nformat nonsense\n")
    with pytest.raises(ProductError, match="broken.ply"):
        from_mesh_file(tmp_path / "broken.ply")


def test_catalog_products():
    archs = list(catalog.archetypes())
    a = archs[0]
    p = from_archetype(a.code)
    assert p.archetype == a.code and p.parameters
    assert p.mesh.bounds[0][2] == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ProductError, match="has no parameter"):
        from_archetype(a.code, {"no_such_parameter": 1.0})
    with pytest.raises(ProductError, match="unknown archetype '999999'"):
        from_archetype("999999")


def test_appearances_and_texture_layout(can):
    rng = np.random.default_rng(0)
    for kind in APPEARANCE_KINDS:
        app = make_appearance(rng, can.mesh, kind)
        assert app.kind == kind
        if kind == "low_texture":
            assert app.side is None and app.cap is None
        else:
            assert app.side.dtype == np.uint8 and app.side.ndim == 3
            # printed: a label has far more texture than a plain colour
            assert cv2.Laplacian(cv2.cvtColor(app.side, cv2.COLOR_RGB2GRAY), cv2.CV_32F).std() > 5
    kinds = {make_appearance(np.random.default_rng(s), can.mesh).kind for s in range(12)}
    assert kinds == set(APPEARANCE_KINDS)
    glossy, matte = (make_appearance(np.random.default_rng(1), can.mesh, k) for k in ("glossy", "matte"))
    assert glossy.roughness < 0.3 < 0.8 <= matte.roughness
    parts = texture_layout(can.mesh)
    assert set(parts) == {"side", "cap"}
    n_corners = sum(len(p["positions"]) for p in parts.values())
    assert n_corners == 3 * len(can.mesh.faces)
    uv = parts["side"]["uv"]
    assert uv[:, 1].min() >= 0 and uv[:, 1].max() <= 1 and uv[:, 0].min() >= 0 and uv[:, 0].max() < 2


def test_placement_is_seeded_and_overridable(can, small_rig):
    a = build_scene(can, small_rig, seed=4)
    b = build_scene(can, small_rig, seed=4)
    assert np.array_equal(a.pose, b.pose) and a.appearance.kind == b.appearance.kind
    assert 0 < np.hypot(*a.pose[:2, 3]) <= 15.0
    c = build_scene(can, small_rig, seed=4, yaw_deg=30.0, offset_mm=(5.0, -2.0))
    assert np.allclose(c.pose[:3, 3], [5.0, -2.0, 0.0])
    assert np.degrees(np.arctan2(c.pose[1, 0], c.pose[0, 0])) == pytest.approx(30.0)
    assert not np.allclose(build_scene(can, small_rig, seed=5).pose, a.pose)


def test_noise_blur_exposure():
    img = np.full((120, 160, 3), 128, np.uint8)
    img[:, 80:] = 200
    clean = Degradations(noise=False)
    assert apply_sensor(img, clean, 1) is img
    noisy = apply_sensor(img, Degradations(), 1).astype(float)
    sd = noisy[:, :70].std()
    assert 1.5 < sd < 4.0  # sqrt(1 + 0.04 * 128) ~ 2.5 levels
    assert noisy[:, 90:].std() > sd  # shot noise grows with signal
    assert np.array_equal(apply_sensor(img, Degradations(), 1), apply_sensor(img, Degradations(), 1))
    assert not np.array_equal(apply_sensor(img, Degradations(), 1), apply_sensor(img, Degradations(), 2))
    blurred = apply_sensor(img, Degradations(noise=False, blur_sigma=1.5), 1).astype(float)
    assert np.all((128 < blurred[60, 79]) & (blurred[60, 79] < 200)) and np.all(blurred[60, 10] == 128)
    gains = [exposure_gain(Degradations(exposure_jitter=0.1), s) for s in range(50)]
    assert 0.05 < np.std(np.log(gains)) < 0.15
    bright = apply_sensor(img, Degradations(noise=False, exposure_jitter=0.1), int(np.argmax(gains)))
    assert bright.mean() > img.mean()
    with pytest.raises(SimError, match="blur_sigma"):
        Degradations(blur_sigma=-1.0)


def test_missing_and_off_calibration_cameras(tmp_path, can, small_rig):
    from sim.capture import simulate_capture

    deg = Degradations(missing_cameras=("c05",), off_calibration_deg=1.0, off_calibration_mm=2.0,
                       off_calibration_cameras=("c10",))
    out = simulate_capture(tmp_path / "cap", can, small_rig, seed=2, degradations=deg, depth=False)
    rig = json.loads((out / "rig.json").read_text())
    names = [v["name"] for v in rig["views"]]
    assert "c05_t00" not in names and len(names) == 24 and not (out / "images" / "c05_t00.png").exists()
    assert any(c["id"] == "c05" for c in rig["cameras"])
    cap = json.loads((out / "capture.json").read_text())
    assert any("c05" in w for w in cap["warnings"])
    truth = json.loads((out / "truth" / "truth.json").read_text())
    assert set(truth["real_camera_poses"]) == {"c10"}
    real = truth["real_camera_poses"]["c10"]
    cam = next(c for c in rig["cameras"] if c["id"] == "c10")
    R_err = np.array(real["R"]) @ np.array(cam["R"]).T
    angle = np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1)))
    assert angle == pytest.approx(1.0, abs=1e-6)
    # the image of c10 no longer matches its calibration: the truth mask (real pose) moved
    scene = build_scene(can, small_rig, seed=2)  # calibrated
    m_cal, _ = scene.render_truth("c10", 0.0)
    m_real = cv2.imread(str(out / "truth" / "masks" / "c10_t00.png"), cv2.IMREAD_GRAYSCALE)
    iou = ((m_cal > 0) & (m_real > 0)).sum() / ((m_cal > 0) | (m_real > 0)).sum()
    assert iou < 0.95
    m_ok = cv2.imread(str(out / "truth" / "masks" / "c11_t00.png"), cv2.IMREAD_GRAYSCALE)
    assert np.array_equal(m_ok, scene.render_truth("c11", 0.0)[0])
    with pytest.raises(SimError, match="c42"):
        build_scene(can, small_rig, 0, Degradations(missing_cameras=("c42",)))


def test_fill_small_holes_keeps_real_openings():
    m = np.zeros((100, 100), bool)
    m[10:90, 10:90] = True
    m[20:22, 20:60] = False  # a slit: filled
    m[40:80, 40:80] = False  # a handle opening (25 % of the area): kept
    out = fill_small_holes(m)
    assert out[21, 30] == 255 and out[60, 60] == 0 and out[5, 5] == 0


def test_render_view_input_errors(can, small_rig):
    scene = build_scene(can, small_rig, seed=1)
    with pytest.raises(RigError, match="expected 5 levels"):
        scene.render_view("c00", 0.0, [1.0], 0)
    with pytest.raises(RigError, match="0..1"):
        scene.render_view("c00", 0.0, [2.0, 1, 1, 1, 1], 0)
    with pytest.raises(RigError, match="no camera 'c99'"):
        scene.render_view("c99", 0.0, None, 0)


def test_view_noise_seed():
    seeds = {view_noise_seed(7, c, t) for c in range(25) for t in range(3)}
    assert len(seeds) == 75
    assert view_noise_seed(7, 3, 1) == view_noise_seed(7, 3, 1) != view_noise_seed(8, 3, 1)


def test_render_from_other_threads_and_after_release(can, small_rig):
    import threading

    from sim.render import release_renderers

    scene = build_scene(can, small_rig, seed=1)
    ref = scene.render_view("c09", 15.0, None, 3)
    out = {}
    th = threading.Thread(target=lambda: out.setdefault("img", scene.render_view("c09", 15.0, None, 3)))
    th.start()
    th.join()
    assert np.array_equal(out["img"], ref)
    release_renderers()
    assert np.array_equal(scene.render_view("c09", 15.0, None, 3), ref)
