"""Whole captures on the CI rig: the calibration against the images, the truth against the
calibration, determinism, lights, mesh files and the CLI."""
from __future__ import annotations

import filecmp
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from tests.sim.conftest import REAL_SCANS, catalog_code, load_json, view_camera


def _detector():
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)


def test_aruco_corners_match_calibration(ci_capture: Path):
    rig = load_json(ci_capture / "rig.json")
    markers = {m["id"]: np.array(m["corners"]) for m in rig["plate"]["targets"]["markers"]}
    det = _detector()
    residuals, strangers = [], 0
    for view in rig["views"]:
        img = cv2.imread(str(ci_capture / view["image"]), cv2.IMREAD_GRAYSCALE)
        assert img is not None and img.shape == (480, 640)
        corners, ids, _ = det.detectMarkers(img)
        if ids is None:
            continue
        K, dist, R, t = view_camera(rig, view)
        rvec, _ = cv2.Rodrigues(R)
        for c, i in zip(corners, ids.ravel()):
            if int(i) not in markers:  # printed product labels can look like a marker
                strangers += 1
                continue
            proj, _ = cv2.projectPoints(markers[int(i)], rvec, t, K, dist)
            residuals.extend(np.linalg.norm(proj.reshape(4, 2) - c.reshape(4, 2), axis=1))
    residuals = np.array(residuals)
    assert strangers <= 0.02 * residuals.size / 4
    assert residuals.size >= 4 * 100, f"only {residuals.size // 4} markers detected"
    assert np.median(residuals) < 1.0, f"median corner residual {np.median(residuals):.3f} px"
    assert np.percentile(residuals, 90) < 2.0


def _projected_mask(mesh: trimesh.Trimesh, K, dist, R, t, shape, ss: int = 8) -> np.ndarray:
    """Pixels whose centre the projected mesh covers: every triangle filled at ``ss`` times
    the resolution (OpenCV fills a polygon's boundary pixels too), sampled at pixel centres."""
    rvec, _ = cv2.Rodrigues(R)
    px, _ = cv2.projectPoints(mesh.vertices.reshape(-1, 1, 3), rvec, t, K, dist)
    hi = ss * (px.reshape(-1, 2) + 0.5) - 0.5
    tri = np.round(hi[mesh.faces] * 16).astype(np.int32)  # 4 fractional bits
    mask = np.zeros((shape[0] * ss, shape[1] * ss), np.uint8)
    for tr in tri:  # one by one: fillPoly of many polygons cancels where they overlap
        cv2.fillConvexPoly(mask, tr, 255, lineType=cv2.LINE_8, shift=4)
    return mask[ss // 2::ss, ss // 2::ss] > 0


def test_truth_masks_match_projected_mesh(ci_capture: Path):
    rig = load_json(ci_capture / "rig.json")
    mesh = trimesh.load(str(ci_capture / "truth" / "mesh.ply"), force="mesh", process=False)
    ious = {}
    for view in rig["views"]:
        truth = cv2.imread(str(ci_capture / "truth" / "masks" / f"{view['name']}.png"), cv2.IMREAD_GRAYSCALE)
        assert set(np.unique(truth)) <= {0, 255}
        proj = _projected_mask(mesh, *view_camera(rig, view), truth.shape)
        m = truth > 0
        ious[view["name"]] = (m & proj).sum() / (m | proj).sum()
    worst = min(ious, key=ious.get)
    assert ious[worst] > 0.99, f"IoU of {worst} is {ious[worst]:.4f}"


def test_truth_depth_lies_on_the_mesh(ci_capture: Path):
    rig = load_json(ci_capture / "rig.json")
    mesh = trimesh.load(str(ci_capture / "truth" / "mesh.ply"), force="mesh", process=False)
    rng = np.random.default_rng(0)
    for view in rig["views"][::6]:
        depth = np.load(ci_capture / "truth" / "depth" / f"{view['name']}.npy")
        mask = cv2.imread(str(ci_capture / "truth" / "masks" / f"{view['name']}.png"), cv2.IMREAD_GRAYSCALE)
        assert depth.dtype == np.float32 and depth.shape == mask.shape
        assert np.all((depth > 0) <= (mask > 0))  # depth only on the product
        v, u = np.nonzero(depth > 0)
        pick = rng.choice(len(u), size=min(300, len(u)), replace=False)
        K, _, R, t = view_camera(rig, view)
        z = depth[v[pick], u[pick]].astype(float)
        xc = np.stack([(u[pick] - K[0, 2]) / K[0, 0] * z, (v[pick] - K[1, 2]) / K[1, 1] * z, z], axis=1)
        X = (xc - t) @ R  # camera -> rig frame
        _, dist, _ = trimesh.proximity.closest_point(mesh, X)
        assert np.max(dist) < 0.05, f"{view['name']}: depth off the mesh by {np.max(dist):.3f} mm"


def test_capture_folder_contract(ci_capture: Path):
    rig = load_json(ci_capture / "rig.json")
    cap = load_json(ci_capture / "capture.json")
    truth = load_json(ci_capture / "truth" / "truth.json")
    names = [v["name"] for v in rig["views"]]
    assert len(names) == 25 and names[0] == "c00_t00" and names[-1] == "c24_t00"
    for v in rig["views"]:
        img = cv2.imread(str(ci_capture / v["image"]), cv2.IMREAD_UNCHANGED)
        assert img.dtype == np.uint8 and img.shape == (480, 640, 3)
        assert (ci_capture / "truth" / "masks" / f"{v['name']}.png").exists()
    assert [v["name"] for v in cap["views"]] == names
    assert {"exposure_us", "camera", "turntable_deg", "image"} <= set(cap["views"][0])
    assert len(cap["light_levels"]) == len(rig["lights"])
    assert truth["archetype"] is not None and truth["parameters"]
    import catalog

    model = catalog.build(truth["archetype"], truth["parameters"])
    pose = np.array(truth["pose"])
    assert np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3)) and pose[2, 3] == 0.0
    mesh = trimesh.load(str(ci_capture / "truth" / "mesh.ply"), force="mesh", process=False)
    assert np.allclose(mesh.bounds[0][2], 0.0, atol=1e-6)
    assert mesh.volume == pytest.approx(model.mesh.volume, rel=1e-6)
    assert (ci_capture / "colmap" / "images.txt").exists() and (ci_capture / "colmap" / "cameras.txt").exists()


def test_same_seed_is_byte_identical(tmp_path):
    from sim.capture import simulate_capture
    from sim.rig import rig_preset

    rig = rig_preset("ci", width=240, height=180)
    box = trimesh.creation.box((70.0, 110.0, 160.0))
    from sim.products import from_trimesh

    prod = from_trimesh(box, "box")
    a = simulate_capture(tmp_path / "a", prod, rig, seed=11)
    handed = {}
    b = simulate_capture(tmp_path / "b", prod, rig, seed=11, on_frame=lambda path, rgb: handed.setdefault(path.name, rgb))
    c = simulate_capture(tmp_path / "c", prod, rig, seed=12, truth=False)
    assert sorted(handed) == sorted(p.name for p in (b / "images").glob("*.png"))   # every view's image, once
    import cv2

    assert all((cv2.imread(str(b / "images" / n))[:, :, ::-1] == rgb).all() for n, rgb in handed.items())
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) > 3 * 25
    for rel in files:
        if rel.name == "capture.json":
            ja, jb = load_json(a / rel), load_json(b / rel)
            for k in ("started_at", "finished_at"):
                ja.pop(k), jb.pop(k)
            assert ja == jb
        else:
            assert filecmp.cmp(a / rel, b / rel, shallow=False), f"{rel} differs between equal seeds"
    assert not filecmp.cmp(a / "images" / "c10_t00.png", c / "images" / "c10_t00.png", shallow=False)
    # a capture assembled view by view (as through the emulated devices) gives the same files
    from sim.capture import write_image
    from sim.render import build_scene, view_noise_seed

    scene = build_scene(prod, rig, seed=11)
    for ci in (0, 13, 24):
        img = scene.render_view(f"c{ci:02d}", 0.0, [1.0] * len(rig.lights), view_noise_seed(11, ci, 0))
        write_image(tmp_path / "one.png", img)
        assert filecmp.cmp(tmp_path / "one.png", a / "images" / f"c{ci:02d}_t00.png", shallow=False)


def _capture_in_new_process(out: Path, seed: int) -> subprocess.Popen:
    """``station sim capture`` of the catalog product in a process of its own: its 25 views
    at one turntable position, 1600 x 1200 pixels, ``images/`` only."""
    cmd = [sys.executable, "-m", "station", "sim", "capture", "--archetype", catalog_code(), "--seed", str(seed),
           "--width", "1600", "--turntable", "0", "--no-truth", "--no-background", "--out", str(out)]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def test_same_seed_is_byte_identical_across_processes(tmp_path):
    """Nothing in an image may depend on the process that renders it. pyrender bound the
    lights in an order that followed their nodes' addresses, and the shader's sum over lights
    in another order left a pixel or two of 3 to 9 of these 25 images one level apart."""
    a, b = tmp_path / "a", tmp_path / "b"
    procs = [_capture_in_new_process(a, 3), _capture_in_new_process(b, 3)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    images = sorted(p.relative_to(a) for p in a.rglob("*.png"))
    assert len(images) == 25
    differ = [str(rel) for rel in images if not filecmp.cmp(a / rel, b / rel, shallow=False)]
    assert not differ, f"{len(differ)} of {len(images)} images differ between two captures of seed 3: {differ}"


def test_lights_bound_in_channel_order():
    """Every scene binds the rig's lights in channel order, whatever their nodes' addresses
    (the scenes are kept alive, so that their nodes lie at different addresses)."""
    from sim.products import from_trimesh
    from sim.render import build_scene
    from sim.rig import rig_preset

    scene = build_scene(from_trimesh(trimesh.creation.box((50.0, 50.0, 50.0)), "cube"),
                        rig_preset("ci", width=64, height=48), seed=0)
    entries = []
    for _ in range(8):
        scene._entry = None  # build the pyrender scene anew
        entries.append(scene._scene())
    for _, gl_scene, lights, _, _ in entries:
        nodes = [node for _, node in lights if node is not None]
        assert len(nodes) >= 2
        assert list(gl_scene.light_nodes) == nodes


def test_lights_off_is_dark():
    from sim.products import from_trimesh
    from sim.render import build_scene, view_noise_seed
    from sim.rig import rig_preset

    rig = rig_preset("ci", width=320, height=240)
    scene = build_scene(from_trimesh(trimesh.creation.cylinder(radius=40.0, height=150.0), "can"), rig, seed=3)
    n = len(rig.lights)
    for cam in ("c02", "c12", "c24"):
        seed = view_noise_seed(3, rig.camera_index(cam), 0)
        on = scene.render_view(cam, 0.0, [1.0] * n, seed).astype(float).mean()
        off = scene.render_view(cam, 0.0, [0.0] * n, seed).astype(float).mean()
        assert off < 0.1 * on, f"{cam}: lights off mean {off:.1f} vs on {on:.1f}"
        key_off = scene.render_view(cam, 0.0, [0.0] + [1.0] * (n - 1), seed).astype(float).mean()
        assert off < key_off < on
    # same arguments, same image
    s = view_noise_seed(3, 5, 0)
    assert np.array_equal(scene.render_view("c05", 0.0, None, s), scene.render_view("c05", 0.0, None, s))


def test_cli_mesh_capture_of_real_scan(tmp_path):
    from typer.testing import CliRunner

    from station.cli import _load
    from station.cli.apps import app

    _load()
    src = REAL_SCANS / "YcbMustardBottle.ply"
    out = tmp_path / "x"
    res = CliRunner().invoke(app, ["sim", "capture", "--mesh", str(src), "--out", str(out), "--rig", "ci",
                                   "--width", "320", "--seed", "4", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["views"] == 25
    truth = load_json(out / "truth" / "truth.json")
    assert truth["archetype"] is None and truth["parameters"] is None and truth["source"] == str(src)
    loaded = trimesh.load(str(src), force="mesh")
    scan = trimesh.Trimesh(loaded.vertices, loaded.faces)  # geometry only: seams merged
    lo, hi = scan.bounds
    scan.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    scan.apply_transform(np.array(truth["pose"]))
    mesh = trimesh.load(str(out / "truth" / "mesh.ply"), force="mesh", process=False)
    assert mesh.vertices.shape == scan.vertices.shape
    assert np.allclose(mesh.vertices, scan.vertices, atol=1e-3)
    assert mesh.bounds[0][2] == pytest.approx(0.0, abs=1e-3)
    # the scan has slits near its lid; masks are solid
    mask = cv2.imread(str(out / "truth" / "masks" / "c08_t00.png"), cv2.IMREAD_GRAYSCALE) > 0
    from scipy import ndimage

    assert (ndimage.binary_fill_holes(mask) & ~mask).sum() == 0


def test_cli_bad_input(tmp_path):
    from typer.testing import CliRunner

    from station.cli import _load
    from station.cli.apps import app

    _load()
    r = CliRunner()
    res = r.invoke(app, ["sim", "capture", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "exactly one of" in res.output
    res = r.invoke(app, ["sim", "capture", "--mesh", str(tmp_path / "nope.ply"), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "nope.ply" in res.output
    res = r.invoke(app, ["sim", "capture", "--random", "--rig", "ci", "--lights", "1,1", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "expected 5 levels" in res.output
    res = r.invoke(app, ["sim", "capture", "--random", "--rig", "ci", "--missing-camera", "c77", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "c77" in res.output
