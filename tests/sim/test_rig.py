"""Rig geometry, rig.json and COLMAP export (no rendering)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sim.errors import RigError
from sim.rig import build_rig, project, rig_preset, rotz, write_colmap


def _elevation(cam) -> float:
    c = cam.centre
    return math.degrees(math.atan2(c[2] - 0.0, math.hypot(c[0], c[1])))


def test_default_rig_layout():
    rig = rig_preset("default")
    assert len(rig.cameras) == 25
    assert rig.turntable_deg == (0.0, 15.0, 30.0)
    rings = {}
    for cam in rig.cameras:
        rings.setdefault(cam.ring, []).append(cam)
        assert (cam.width, cam.height) == (1280, 960)
        # a rotation, and the camera looks toward the product (optical axis hits the Z axis region)
        assert np.allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(cam.R) == pytest.approx(1.0)
    assert {k: len(v) for k, v in rings.items()} == {"low": 8, "mid": 8, "high": 8, "top": 1}
    low_elev = [math.degrees(math.asin(-c.R[2, 2])) for c in rings["low"]]  # optical axis below horizon
    assert all(0.0 <= e <= 10.0 for e in low_elev)
    az = {ring: sorted(round(math.degrees(math.atan2(c.centre[1], c.centre[0])) % 360, 3) for c in cams)
          for ring, cams in rings.items() if ring != "top"}
    assert az["low"][0] != az["mid"][0] != az["high"][0]  # staggered rings
    top = rings["top"][0]
    assert np.allclose(top.R[2], [0, 0, -1])  # looks straight down
    # views: every camera at every turntable position; 24 azimuths per ring
    views = rig.views()
    assert len(views) == 75
    low_az = {round((math.degrees(math.atan2(c.centre[1], c.centre[0])) - a) % 360, 3)
              for c in rings["low"] for a in rig.turntable_deg}
    assert len(low_az) == 24


def test_view_pose_composition():
    rig = rig_preset("ci", turntable_deg=(0.0, 40.0))
    cam = rig.cameras[3]
    v = next(v for v in rig.views() if v.camera == cam.id and v.turntable_index == 1)
    assert v.name == "c03_t01"
    assert np.allclose(v.R, cam.R @ rotz(40.0))
    assert np.allclose(v.t, cam.t)
    # a point on the plate turned by +40 deg is seen by the view where the unturned point is
    X = np.array([100.0, 20.0, 5.0])
    seen_turned = v.R @ X + v.t
    assert np.allclose(seen_turned, cam.R @ (rotz(40.0) @ X) + cam.t)


def test_rig_json_contract():
    rig = rig_preset("ci")
    doc = rig.to_json()
    assert doc["version"] == 1 and doc["units"] == "mm"
    cam = doc["cameras"][0]
    assert set(cam) >= {"id", "ring", "width", "height", "K", "dist", "R", "t"}
    assert len(cam["dist"]) == 5
    assert doc["turntable"]["axis"] == [0.0, 0.0, 1.0]
    tg = doc["plate"]["targets"]
    assert tg["type"] == "aruco" and tg["dictionary"] == "DICT_4X4_50" and tg["marker_size"] == 30.0
    for m in tg["markers"]:
        c = np.array(m["corners"])
        assert c.shape == (4, 3) and np.allclose(c[:, 2], 0.0)
        sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
        assert np.allclose(sides, 30.0)
        # top-left, top-right, bottom-right, bottom-left seen from above: clockwise
        e1, e2 = c[1] - c[0], c[2] - c[1]
        assert e1[0] * e2[1] - e1[1] * e2[0] < 0
    lights = doc["lights"]
    assert [li["channel"] for li in lights] == list(range(len(lights)))
    assert {li["type"] for li in lights} == {"directional", "backdrop"}
    v = doc["views"][0]
    assert set(v) >= {"name", "camera", "turntable_index", "turntable_deg", "R", "t", "image"}
    assert v["image"] == f"images/{v['name']}.png"


def test_colmap_round_trip(tmp_path):
    from scipy.spatial.transform import Rotation

    rig = rig_preset("ci", turntable_deg=(0.0, 15.0))
    views = rig.views()
    write_colmap(tmp_path, rig, views)
    cams = [ln.split() for ln in (tmp_path / "cameras.txt").read_text().splitlines() if not ln.startswith("#")]
    assert len(cams) == len(rig.cameras)
    cid, model, w, h, *params = cams[5]
    c = rig.cameras[5]
    assert model == "OPENCV" and (int(w), int(h)) == (c.width, c.height)
    assert np.allclose([float(p) for p in params[:4]], [c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]])
    lines = [ln for ln in (tmp_path / "images.txt").read_text().splitlines() if not ln.startswith("#")]
    data = lines[0::2]
    assert len(data) == len(views)
    for ln, v in zip(data, views):
        f = ln.split()
        qw, qx, qy, qz, tx, ty, tz = map(float, f[1:8])
        R = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()
        assert np.allclose(R, v.R, atol=1e-9) and np.allclose([tx, ty, tz], v.t, atol=1e-6)
        assert int(f[8]) == v.camera_index + 1 and f[9] == f"{v.name}.png"
    assert (tmp_path / "points3D.txt").exists()


def test_projection_of_plate_centre_is_near_image_centre_for_top_camera():
    rig = rig_preset("ci")
    top = rig.cameras[-1]
    px = project(np.zeros((1, 3)), top.K, top.dist, top.R, top.t)[0]
    assert np.allclose(px, top.K[:2, 2], atol=1e-6)


def test_bad_rig_inputs():
    with pytest.raises(RigError, match="unknown rig preset 'huge'"):
        rig_preset("huge")
    with pytest.raises(RigError, match="resolution"):
        build_rig(width=8, height=8)
    with pytest.raises(RigError, match="turntable"):
        rig_preset("ci", turntable_deg=())
    with pytest.raises(RigError, match="no camera 'c99'"):
        rig_preset("ci").camera("c99")
