"""The reconstruct stage end to end: calibration check, segmentation, bad input."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

from pipeline.errors import CaptureFolderError, ImageError, PipelineError, ReconstructionError, SegmentationError
from pipeline.reconstruct import ReconstructConfig, SegmentConfig, reconstruct
from tests.pipeline import synth


@pytest.fixture(scope="module")
def small_rig():
    # 12 cameras, one turntable position: enough other views for the plate background model.
    return synth.make_rig(n_turntable=1, rings=("low", "mid", "high", "top") * 3)


@pytest.fixture(scope="module")
def shaded_capture(tmp_path_factory, small_rig):
    """12 shaded views (backdrop, plate with targets, a red box) and exact truth masks."""
    root = tmp_path_factory.mktemp("shaded")
    prod = synth.on_plate(trimesh.creation.box((70.0, 45.0, 90.0)))
    m_rig, _ = synth.place(prod, 20.0, 5.0, -5.0)
    synth.write_capture(root, m_rig, small_rig, images=True)
    return root


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def _job_is_clean(job):
    return not job.exists() or not any(p.name.startswith(".reconstruct") or p.name == "reconstruct" for p in job.iterdir())


def test_calibration_check_names_a_moved_camera(shaded_capture, tmp_path):
    cap = _copy(shaded_capture, tmp_path / "cap")
    rig = json.loads((cap / "rig.json").read_text())
    # Camera c01 tilted by 2 degrees on its mount after calibration (a rotation about its
    # centre): rig.json no longer matches its images.
    a = np.radians(2.0)
    tilt = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    for v in rig["views"]:
        if v["camera"] == "c01":
            v["R"] = (tilt @ np.asarray(v["R"])).tolist()
            v["t"] = (tilt @ np.asarray(v["t"])).tolist()
    (cap / "rig.json").write_text(json.dumps(rig))
    out = reconstruct(cap, tmp_path / "job", ReconstructConfig(voxel_mm=2.0))
    calib = out["results"]["calibration"]
    assert calib["moved"] == ["c01"], calib
    assert any("camera c01 moved" in w for w in out["warnings"])
    assert all(c["median_px"] < 1.5 for k, c in calib["cameras"].items() if k != "c01")
    assert "c01_t00" not in out["results"]["views_used"]
    stage = json.loads((tmp_path / "job" / "reconstruct" / "stage.json").read_text())
    assert stage["warnings"] == out["warnings"]


def test_segmentation_of_shaded_views(shaded_capture, tmp_path):
    out = reconstruct(shaded_capture, tmp_path / "job", ReconstructConfig(voxel_mm=1.0))
    assert out["results"]["calibration"]["moved"] == []
    ious = []
    for p in sorted((shaded_capture / "truth" / "masks").iterdir()):
        t = cv2.imread(str(p), 0) > 0
        m = cv2.imread(str(tmp_path / "job" / "reconstruct" / "masks" / p.name), 0) > 0
        ious.append((t & m).sum() / (t | m).sum())
    # Measured: median 0.90, worst 0.78 (dark side faces close to the backdrop lose pixels).
    assert np.median(ious) > 0.88 and min(ious) > 0.7, np.round(ious, 3)
    mesh = trimesh.load(tmp_path / "job" / "reconstruct" / "mesh.ply")
    assert mesh.is_watertight


def test_empty_image_is_a_clear_error(shaded_capture, tmp_path):
    cap = _copy(shaded_capture, tmp_path / "cap")
    (cap / "images" / "c02_t00.png").write_bytes(b"")
    with pytest.raises(ImageError, match=r"c02_t00.png is empty"):
        reconstruct(cap, tmp_path / "job")
    assert _job_is_clean(tmp_path / "job")


def test_unreadable_image_is_a_clear_error(shaded_capture, tmp_path):
    cap = _copy(shaded_capture, tmp_path / "cap")
    (cap / "images" / "c00_t00.png").write_bytes(b"not a png at all")
    with pytest.raises(ImageError, match=r"c00_t00.png is not a readable image"):
        reconstruct(cap, tmp_path / "job")
    assert _job_is_clean(tmp_path / "job")


def test_images_that_do_not_match_rig_json(shaded_capture, tmp_path):
    cap = _copy(shaded_capture, tmp_path / "cap")
    img = cv2.imread(str(cap / "images" / "c01_t00.png"))
    cv2.imwrite(str(cap / "images" / "c01_t00.png"), cv2.resize(img, (320, 240)))
    with pytest.raises(ImageError, match=r"c01_t00.png is 320x240 px but its camera in rig.json is 640x480"):
        reconstruct(cap, tmp_path / "job")
    (cap / "images" / "c01_t00.png").unlink()
    with pytest.raises(ImageError, match=r"c01_t00.png of view c01_t00 is missing"):
        reconstruct(cap, tmp_path / "job")
    (cap / "rig.json").write_text("{not json")
    with pytest.raises(CaptureFolderError, match="rig.json is not readable JSON"):
        reconstruct(cap, tmp_path / "job")
    assert _job_is_clean(tmp_path / "job")


def test_capture_with_no_product(tmp_path, small_rig):
    synth.write_capture(tmp_path / "cap", None, small_rig, images=True)
    with pytest.raises((SegmentationError, ReconstructionError), match="no product") as exc:
        reconstruct(tmp_path / "cap", tmp_path / "job")
    assert isinstance(exc.value, PipelineError)
    assert _job_is_clean(tmp_path / "job")


def test_rerun_replaces_the_previous_output(shaded_capture, tmp_path):
    job = tmp_path / "job"
    cfg = ReconstructConfig(voxel_mm=2.0, check_calibration=False, segment=SegmentConfig(hull_consistency=False))
    reconstruct(shaded_capture, job, cfg)
    first = (job / "reconstruct" / "stage.json").read_text()
    reconstruct(shaded_capture, job, cfg)
    assert (job / "reconstruct" / "stage.json").read_text() != first  # new timings, same place
    assert sorted(p.name for p in job.iterdir()) == ["reconstruct"]


def test_calibrate_rig_recovers_a_moved_camera(shaded_capture, tmp_path):
    from pipeline.calibrate import calibrate_rig
    from pipeline.reconstruct import check_calibration, load_capture

    cap = _copy(shaded_capture, tmp_path / "cap")
    good = json.loads((cap / "rig.json").read_text())
    rig = json.loads((cap / "rig.json").read_text())
    a = np.radians(2.0)
    tilt = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    for c in rig["cameras"] + rig["views"]:
        if c.get("camera", c.get("id")) == "c02":
            c["R"] = (tilt @ np.asarray(c["R"])).tolist()
            c["t"] = (tilt @ np.asarray(c["t"])).tolist()
    (cap / "rig.json").write_text(json.dumps(rig))
    res = calibrate_rig(cap, tmp_path / "rig.json")
    assert all(r["rms_px"] < 1.0 for r in res["cameras"].values()), res
    new = json.loads((tmp_path / "rig.json").read_text())
    c2 = next(c for c in new["cameras"] if c["id"] == "c02")
    g2 = next(c for c in good["cameras"] if c["id"] == "c02")
    dR = np.asarray(c2["R"]) @ np.asarray(g2["R"]).T
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.3
    # The recalibrated rig passes the calibration check.
    (cap / "rig.json").write_text((tmp_path / "rig.json").read_text())
    capture = load_capture(cap)
    check = check_calibration(capture, {v.name: v.read_image() for v in capture.views})
    assert check["moved"] == []
