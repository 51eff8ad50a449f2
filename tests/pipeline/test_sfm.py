"""SfM mode: cameras recovered from the images and the plate targets, calibration withheld.

One simulated capture on the CI rig (25 cameras at 640x480, two turntable positions) whose
cameras all moved since calibration (rig.json keeps the old poses; truth.json has the real
ones). The reconstruct stage runs once in its default configuration: the calibration check
flags every camera, the stage switches to SfM mode and carves with the recovered cameras.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from pipeline.errors import ReconstructionError
from pipeline.reconstruct import ReconstructConfig, load_capture, reconstruct, reconstruct_from_masks
from pipeline.reconstruct.sfm import SfmConfig, recover_views, views_from_report

TURNTABLE = (0.0, 20.0)


@pytest.fixture(scope="session")
def moved_capture(tmp_path_factory) -> Path:
    from sim.capture import simulate_capture
    from sim.degrade import Degradations
    from sim.rig import rig_preset

    root = tmp_path_factory.mktemp("sfm_capture")
    simulate_capture(root, "040102", rig=rig_preset("ci", turntable_deg=TURNTABLE), seed=3, yaw_deg=25.0,
                     offset_mm=(6.0, -4.0), appearance="label",
                     degradations=Degradations(off_calibration_deg=2.0, off_calibration_mm=5.0), depth=False)
    return root


@pytest.fixture(scope="session")
def sfm_stage(moved_capture, tmp_path_factory) -> dict:
    job = tmp_path_factory.mktemp("sfm_job")
    return reconstruct(moved_capture, job, ReconstructConfig())


def _real_poses(root: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """View name -> real (R, t) of the capture's views (truth.json's moved cameras)."""
    from sim.rig import rotz

    real = json.loads((root / "truth" / "truth.json").read_text())["real_camera_poses"]
    out = {}
    for v in load_capture(root).views:
        p = real[v.camera]
        out[v.name] = (np.asarray(p["R"]) @ rotz(v.turntable_deg), np.asarray(p["t"]))
    return out


def _mean_distance_mm(mesh: trimesh.Trimesh, truth: trimesh.Trimesh) -> float:
    import igl

    pts, _ = trimesh.sample.sample_surface(mesh, 20000, seed=0)
    d2, _, _ = igl.point_mesh_squared_distance(np.asarray(pts, float), np.asarray(truth.vertices, float),
                                               np.asarray(truth.faces, np.int64))
    return float(np.sqrt(d2).mean())


def test_stage_switches_to_sfm_when_the_cameras_moved(sfm_stage, moved_capture):
    res = sfm_stage["results"]
    assert res["mode"] == "sfm"
    assert len(res["calibration"]["moved"]) == 25
    assert any("structure from motion" in w for w in sfm_stage["warnings"])
    rep = res["sfm"]
    assert rep["views_total"] == 50 and rep["views_placed"] == 50 and not rep["unplaced"]
    assert rep["sfm_views"] == 25 and rep["registered"] >= 20
    assert rep["reprojection_px"] < 1.0
    assert rep["targets"]["corner_rms_mm"] < 1.0
    assert len(rep["targets"]["markers_used"]) >= 8
    # Every view's plate targets, turntable-placed views included, re-project to within pixels.
    assert rep["target_check"]["views"] >= 45 and rep["target_check"]["median_px"] < 1.5
    assert res["mesh"]["watertight"] and len(res["views_used"]) >= 40
    assert "sfm" in sfm_stage["timings_s"]
    # Segmented (empty-rig images lined up with the moved views) and carved with the recovered cameras.
    mesh = trimesh.load(Path(sfm_stage["dir"]) / "mesh.ply", force="mesh")
    assert _mean_distance_mm(mesh, trimesh.load(moved_capture / "truth" / "mesh.ply", force="mesh")) < 1.0


def test_recovered_cameras_match_the_real_ones(sfm_stage, moved_capture):
    cap = load_capture(moved_capture)
    views = views_from_report(cap, sfm_stage["results"]["sfm"])
    real = _real_poses(moved_capture)
    assert len(views) == 50
    C = np.array([v.centre for v in views])
    T = np.array([-R.T @ t for R, t in (real[v.name] for v in views)])
    # Scale: spread of the camera centres (about 700 mm from the plate) against the real one.
    scale = np.linalg.norm(C - C.mean(0), axis=1).sum() / np.linalg.norm(T - T.mean(0), axis=1).sum()
    assert abs(scale - 1) < 0.005
    d = np.linalg.norm(C - T, axis=1)
    assert np.median(d) < 3.0 and np.percentile(d, 90) < 12.0
    ang = [np.degrees(np.arccos(np.clip((np.trace(real[v.name][0].T @ v.R) - 1) / 2, -1, 1))) for v in views]
    assert np.median(ang) < 0.3
    # The views at 20 deg are placed by the turntable angle: as good as those SfM saw at 0 deg.
    by = {v.name: dv for v, dv in zip(views, d)}
    for v in views:
        if v.turntable_deg == TURNTABLE[1]:
            twin = v.name.replace("_t01", "_t00")
            assert abs(by[v.name] - by[twin]) < 0.5, v.name
    # rig.json's poses (the cameras before they moved) are 2 degrees off.
    old = [np.degrees(np.arccos(np.clip((np.trace(real[v.name][0].T @ v.R) - 1) / 2, -1, 1))) for v in cap.views]
    assert np.median(old) > 1.5


def test_hull_from_recovered_cameras_matches_the_product(sfm_stage, moved_capture):
    cap = load_capture(moved_capture)
    views = views_from_report(cap, sfm_stage["results"]["sfm"])
    masks = [cv2.imread(str(moved_capture / "truth" / "masks" / f"{v.name}.png"), 0) > 0 for v in views]
    mesh, _ = reconstruct_from_masks(views, masks, cap.plate_diameter, ReconstructConfig(voxel_mm=1.0, tolerated_misses=0))
    truth = trimesh.load(moved_capture / "truth" / "mesh.ply", force="mesh")
    # The same silhouettes carved with the real cameras are about 0.3 mm off (visual hull, 1 mm voxel).
    assert _mean_distance_mm(mesh, truth) < 1.0
    assert abs(mesh.volume / truth.volume - 1) < 0.1


def _copy_with_targets(src: Path, dst: Path, markers: list | None) -> Path:
    dst.mkdir()
    (dst / "images").symlink_to((src / "images").resolve())
    rig = json.loads((src / "rig.json").read_text())
    rig["plate"]["targets"]["markers"] = markers if markers is not None else []
    (dst / "rig.json").write_text(json.dumps(rig))
    return dst


def test_no_plate_targets_is_a_clear_error(moved_capture, tmp_path):
    cap = load_capture(_copy_with_targets(moved_capture, tmp_path / "none", None))
    images = {v.name: v.read_image() for v in cap.views[:1]}
    with pytest.raises(ReconstructionError, match="lists no plate targets"):
        recover_views(cap, images, None, SfmConfig())


def test_targets_not_in_the_images_is_a_clear_error(moved_capture, tmp_path):
    # rig.json lists targets whose ids the plate in the images does not carry.
    rig = json.loads((moved_capture / "rig.json").read_text())
    markers = [dict(m, id=m["id"] + 30) for m in rig["plate"]["targets"]["markers"]]
    cap = load_capture(_copy_with_targets(moved_capture, tmp_path / "other", markers))
    images = {v.name: v.read_image() for v in cap.views}
    with pytest.raises(ReconstructionError, match=r"only 0 of the 16 plate targets .* at least 3 are needed"):
        recover_views(cap, images, None, SfmConfig())
    shutil.rmtree(tmp_path / "other")
