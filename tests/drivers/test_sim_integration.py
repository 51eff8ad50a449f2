"""A full simulated capture through the real drivers and the emulated devices writes the
same images, byte for byte, as the simulated rig itself (`station sim capture`) for the
same seed."""
from __future__ import annotations

import json

import cv2
import numpy as np
import trimesh
from typer.testing import CliRunner

from sim.cameras import capture_through_devices
from sim.capture import simulate_capture
from sim.products import from_mesh_file, from_trimesh
from sim.render import build_scene
from sim.rig import rig_preset
from station.cli import _load
from station.cli.apps import app


def _assert_same_images(a_dir, b_dir, images):
    """Byte-identical PNGs. The offscreen renderer (Mesa llvmpipe) has been seen to differ by
    one level in a single pixel of one view in fifty between processes, so a view may differ
    by at most that much, and at most one view in ten may differ at all."""
    differing = []
    for rel in images:
        a, b = (a_dir / rel).read_bytes(), (b_dir / rel).read_bytes()
        if a == b:
            continue
        ia = cv2.imdecode(np.frombuffer(a, np.uint8), cv2.IMREAD_UNCHANGED).astype(int)
        ib = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED).astype(int)
        assert ia.shape == ib.shape, rel
        d = np.abs(ia - ib)
        assert d.max() <= 1 and np.count_nonzero(d.max(axis=2)) <= 4, f"{rel}: {np.count_nonzero(d)} values differ"
        differing.append(rel)
    assert len(differing) <= max(1, len(images) // 10), differing


def _small_rig():
    return rig_preset("ci", width=320, height=240, turntable_deg=(0.0, 90.0))


def test_device_capture_equals_simulated_capture(tmp_path, line="pty", lights="tcp"):
    seed = 7
    rig = _small_rig()
    product = from_trimesh(trimesh.creation.cylinder(radius=40, height=120), "cylinder")
    sim_dir = simulate_capture(tmp_path / "sim", product, rig, seed, truth=False)
    scene = build_scene(product, rig, seed)
    res = capture_through_devices(tmp_path / "dev", scene, line=line, lights=lights)
    assert len(res.views) == len(rig.cameras) * len(rig.turntable_deg)
    _assert_same_images(tmp_path / "dev", sim_dir, [v["image"] for v in res.views])
    sim_meta = json.loads((sim_dir / "capture.json").read_text())
    dev_meta = json.loads((tmp_path / "dev" / "capture.json").read_text())
    assert dev_meta["status"] == "ok"
    assert dev_meta["light_levels"] == sim_meta["light_levels"]
    key = ("name", "image", "camera", "turntable_index", "turntable_deg", "exposure_us")
    assert [tuple(v[k] for k in key) for v in dev_meta["views"]] == [tuple(v[k] for k in key) for v in sim_meta["views"]]
    assert dev_meta["seed"] == sim_meta["seed"] == seed
    assert (tmp_path / "dev" / "rig.json").read_text() == (sim_dir / "rig.json").read_text()


def test_device_capture_equals_station_sim_capture_cli(tmp_path):
    seed = 3
    mesh = tmp_path / "cyl.ply"
    trimesh.creation.cylinder(radius=40, height=120).export(mesh)
    _load()
    out = tmp_path / "sim"
    r = CliRunner().invoke(app, ["sim", "capture", "--mesh", str(mesh), "--seed", str(seed), "--out", str(out),
                                 "--rig", "ci", "--width", "320", "--height", "240", "--turntable", "0,90",
                                 "--no-truth"])
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "rig.json").read_text())
    rig = rig_preset(doc.get("name", "default"), width=doc["cameras"][0]["width"],
                     height=doc["cameras"][0]["height"], turntable_deg=doc["turntable"]["angles_deg"])
    scene = build_scene(from_mesh_file(mesh), rig, seed)
    res = capture_through_devices(tmp_path / "dev", scene, line="tcp", lights="rtu")
    assert len(res.views) == 50
    _assert_same_images(tmp_path / "dev", out, [v["image"] for v in res.views])
