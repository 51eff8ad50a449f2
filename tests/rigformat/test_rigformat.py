"""rig.json through `rigformat`: round trips, the files the earlier writers left, clear errors for
malformed files, and one reader for the simulated and the hardware rig's captures."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import rigformat
from rigformat import RigFileError, read_rig, write_rig


def _sim_rig_json(tmp_path: Path, preset: str = "default") -> Path:
    from sim.rig import rig_preset, write_rig_json

    return write_rig_json(tmp_path / "rig.json", rig_preset(preset))


# ------------------------------------------------------------------ round trips

def test_default_preset_round_trips_exactly(tmp_path):
    from sim.rig import rig_preset

    rig = rig_preset("default")
    desc = rig.description()
    path = write_rig(tmp_path / "rig.json", desc)
    back = read_rig(path)
    assert back == desc                                   # every array bit for bit, every key
    assert len(back.cameras) == 25 and len(back.views) == 75 and len(back.lights) == 5
    for cam, orig in zip(back.cameras, rig.cameras):
        assert cam.K.dtype == np.float64 and np.array_equal(cam.K, orig.K) and np.array_equal(cam.R, orig.R)
        assert np.array_equal(cam.centre, orig.centre)
    # written again, the same bytes; and the document is the simulated rig's own
    assert write_rig(tmp_path / "again.json", back).read_bytes() == path.read_bytes()
    assert json.loads(path.read_text()) == rig.to_json()
    # one change is seen
    moved = replace(back, cameras=(replace(back.cameras[0], t=back.cameras[0].t + 1e-9),) + back.cameras[1:])
    assert moved != desc


def test_write_is_whole_or_absent(tmp_path):
    path = _sim_rig_json(tmp_path, "ci")
    assert [p.name for p in tmp_path.iterdir()] == ["rig.json"]   # no temporary file left beside it
    assert json.loads(path.read_text())["version"] == rigformat.FORMAT_VERSION


def test_camera_model_is_shared_by_the_sim_and_the_pipeline(tmp_path):
    """The simulated rig's cameras and the pipeline's views are one pinhole model (`centre`,
    `project`)."""
    from pipeline.reconstruct.capture import View as PipelineView
    from sim.rig import Camera, project, rig_preset

    assert Camera is rigformat.Camera and issubclass(PipelineView, rigformat.Pinhole)
    rig = rig_preset("ci")
    cam = rig.cameras[4]
    X = np.random.default_rng(1).uniform(-100, 100, (20, 3)) + [0, 0, 50]
    uv, z = cam.project(X)
    assert np.array_equal(uv, project(X, cam.K, cam.dist, cam.R, cam.t))
    assert np.allclose(z, (X @ cam.R.T + cam.t)[:, 2])
    assert not hasattr(cam, "center") and not hasattr(PipelineView, "center")


# ------------------------------------------------------------------ old files

def _old_style_doc() -> dict:
    """A rig.json as the earlier writers left them: no version, no name or lights, whole
    numbers where the simulator writes floats, a 4-coefficient distortion, keys this module
    does not know (kept)."""
    R = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]
    return {
        "units": "mm",
        "cameras": [{"id": "c00", "ring": "top", "width": 64, "height": 48,
                     "K": [[60, 0, 31.5], [0, 60, 23.5], [0, 0, 1]], "dist": [0, 0, 0, 0],
                     "R": R, "t": [0, 0, 800], "serial": "A123"}],
        "turntable": {"axis": [0, 0, 1], "origin": [0, 0, 0], "angles_deg": [0, 90]},
        "plate": {"diameter": 400, "backdrop": "grey",
                  "targets": {"type": "aruco", "dictionary": "DICT_4X4_50", "marker_size": 30,
                              "markers": [{"id": 0, "corners": [[0, 0, 0], [30, 0, 0], [30, -30, 0], [0, -30, 0]]}]}},
        "views": [{"name": "c00_t00", "camera": "c00", "turntable_index": 0, "turntable_deg": 0, "R": R,
                   "t": [0, 0, 800], "image": "images/c00_t00.png"}],
        "operator": "calibrated by hand",
    }


def test_reads_old_files_and_keeps_their_content(tmp_path):
    doc = _old_style_doc()
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(doc, indent=2) + "\n")         # as `station rig calibrate` wrote it
    rig = read_rig(path)
    cam = rig.cameras[0]
    assert cam.dist.shape == (5,) and not cam.dist.any()
    assert np.array_equal(cam.centre, [0.0, 0.0, 800.0])
    assert rig.name is None and rig.lights is None and rig.turntable.angles_deg == (0.0, 90.0)
    assert cam.extra == {"serial": "A123"} and rig.extra == {"operator": "calibrated by hand"}
    out = write_rig(tmp_path / "copy" / "rig.json", rig)
    again = json.loads(out.read_text())
    assert again.pop("version") == rigformat.FORMAT_VERSION
    assert again["cameras"][0].pop("dist") == [0.0] * 5 and doc["cameras"][0].pop("dist") == [0, 0, 0, 0]
    assert again == doc                                           # every other key and value kept
    assert read_rig(out) == rig


def test_reads_the_pipeline_tests_synthetic_rig(tmp_path):
    from tests.pipeline import synth

    path = tmp_path / "rig.json"
    path.write_text(json.dumps(synth.make_rig(n_turntable=2)))
    rig = read_rig(path)
    assert len(rig.cameras) == 4 and len(rig.views) == 8 and rig.lights is None
    assert json.loads(json.dumps(rigformat.dump_rig(rig))) == json.loads(path.read_text())


def test_newer_format_is_refused(tmp_path):
    path = tmp_path / "rig.json"
    doc = json.loads(_sim_rig_json(tmp_path, "ci").read_text())
    path.write_text(json.dumps({**doc, "version": 2}))
    with pytest.raises(RigFileError, match=r"rig\.json: version is 2, a newer format .* expected version 1"):
        read_rig(path)


# ------------------------------------------------------------------ malformed files

def _broken(tmp_path: Path, change) -> Path:
    doc = json.loads(_sim_rig_json(tmp_path, "ci").read_text())
    change(doc)
    path = tmp_path / "broken" / "rig.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(doc))
    return path


def test_missing_camera_intrinsics(tmp_path):
    path = _broken(tmp_path, lambda d: d["cameras"][3].pop("K"))
    with pytest.raises(RigFileError) as ei:
        read_rig(path)
    e = ei.value
    assert e.path == str(path) and e.field == "cameras[3].K"
    assert str(e) == (f"{path}: cameras[3].K (camera c03) is missing, "
                      "expected the intrinsics, a 3x3 matrix of numbers (pixels)")


def test_rotation_of_the_wrong_shape(tmp_path):
    path = _broken(tmp_path, lambda d: d["views"][2].update(R=[r[:2] for r in d["views"][2]["R"]]))
    with pytest.raises(RigFileError) as ei:
        read_rig(path)
    assert ei.value.field == "views[2].R"
    assert str(ei.value) == (f"{path}: views[2].R (view c02_t00) is a 3x2 matrix, "
                             "expected a 3x3 rotation matrix of numbers")
    path = _broken(tmp_path, lambda d: d["cameras"][0].update(R=[[1, 0], [0, 1], [0, 0]]))
    with pytest.raises(RigFileError, match=r"cameras\[0\]\.R \(camera c00\) is a 3x2 matrix, expected a 3x3"):
        read_rig(path)


def test_string_where_a_number_belongs(tmp_path):
    def change(d):
        d["cameras"][1]["K"][0][2] = "319.5"

    path = _broken(tmp_path, change)
    with pytest.raises(RigFileError) as ei:
        read_rig(path)
    assert ei.value.field == "cameras[1].K"
    assert str(ei.value) == (f"{path}: cameras[1].K (camera c01) holds the string '319.5' at [0][2], "
                             "expected a 3x3 matrix of numbers (pixels)")
    path = _broken(tmp_path, lambda d: d["cameras"][0].update(width="640"))
    with pytest.raises(RigFileError, match=r"rig\.json: cameras\[0\]\.width \(camera c00\) is the string '640', "
                                           r"expected a whole number"):
        read_rig(path)
    path = _broken(tmp_path, lambda d: d["plate"].update(diameter="440 mm"))
    with pytest.raises(RigFileError, match=r"plate\.diameter is the string '440 mm', expected a finite number"):
        read_rig(path)


def test_not_json_at_all(tmp_path):
    path = tmp_path / "rig.json"
    path.write_bytes(b"\x89PNG\r\n\x1a\n not a rig description")
    with pytest.raises(RigFileError) as ei:
        read_rig(path)
    assert ei.value.path == str(path) and ei.value.field == ""
    assert str(ei.value).startswith(f"{path} ") and "expected" in str(ei.value)
    path.write_text("{not json")
    with pytest.raises(RigFileError, match=r"rig\.json is not readable JSON: .*, expected a JSON document"):
        read_rig(path)
    path.write_text("[1, 2, 3]")
    with pytest.raises(RigFileError, match=r"rig\.json holds a list of 3 numbers, expected a JSON object"):
        read_rig(path)
    with pytest.raises(RigFileError, match=r"nowhere/rig\.json is missing"):
        read_rig(tmp_path / "nowhere" / "rig.json")


def test_other_checks_name_the_field(tmp_path):
    cases = [
        (lambda d: d["views"][5].update(camera="c99"), r"views\[5\]\.camera \(view c05_t00\) names camera 'c99', "
                                                       r"expected one of the cameras \(c00, "),
        (lambda d: d["cameras"][2].update(id="c01"), r"cameras list the camera id\(s\) c01 more than once"),
        (lambda d: d["cameras"][0].update(dist=[0, 0]), r"cameras\[0\]\.dist \(camera c00\) is a list of 2 numbers"),
        (lambda d: d["views"][0]["t"].__setitem__(1, None), r"views\[0\]\.t \(view c00_t00\) holds null at \[1\]"),
        (lambda d: d.update(units="m"), r"units is the string 'm', expected 'mm'"),
        (lambda d: d["plate"]["targets"]["markers"][3].pop("corners"),
         r"plate\.targets\.markers\[3\]\.corners \(marker 3\) is missing"),
        (lambda d: d["lights"][1].update(pose=[[1, 0, 0, 0]]), r"lights\[1\]\.pose \(light channel 1\) is a 1x4 matrix"),
        (lambda d: d.update(cameras=[]), r"cameras is an empty list, expected a list of at least one camera"),
    ]
    for change, message in cases:
        with pytest.raises(RigFileError, match=message):
            read_rig(_broken(tmp_path, change))


def test_the_pipeline_names_the_field_too(tmp_path):
    from pipeline.errors import CaptureFolderError
    from pipeline.reconstruct.capture import load_capture

    path = _broken(tmp_path, lambda d: d["cameras"][3].pop("K"))
    with pytest.raises(CaptureFolderError, match=r"rig\.json: cameras\[3\]\.K \(camera c03\) is missing"):
        load_capture(path.parent)


# ------------------------------------------------------------------ one reader for both rigs

def test_simulated_and_hardware_captures_are_read_by_one_function(tmp_path):
    """The simulated capture (`sim.capture.simulate_capture`) and the hardware rig's capture
    (`drivers.Rig.capture` with the calibration the station reads, `station.rig.RealRigBackend`)
    write rig.json that `rigformat.read_rig` reads, the pipeline through it."""
    import trimesh

    from drivers.rig import CapturePlan, Rig
    from pipeline.reconstruct.capture import load_capture
    from sim.cameras import SimCamera
    from sim.capture import simulate_capture
    from sim.devices.rig import EmulatedRig
    from sim.products import from_trimesh
    from sim.render import build_scene
    from sim.rig import build_rig

    rig = build_rig("small", 64, 48, (0.0, 90.0), rings=(("mid", 30.0, 0.0, 80.0),), per_ring=2, top=False)
    product = from_trimesh(trimesh.creation.cylinder(radius=40, height=120), "cylinder")
    sim_dir = simulate_capture(tmp_path / "sim", product, rig, seed=3, truth=False, background=False)

    # the hardware path: the station reads its calibration (`station rig calibrate` wrote it)
    # and the drivers' rig writes it into the capture
    calibration = read_rig(_sim_calibration(tmp_path / "calibration", rig))
    scene = build_scene(product, rig, 3)
    hw_dir = tmp_path / "hw"
    with EmulatedRig(line="tcp", lights="tcp", light_channels=len(rig.lights)) as emu:
        trig, lights, turn = emu.drivers(timeout=0.5)
        cams = [SimCamera(scene, c.id, i, 3, emu.trigger_model, emu.light_model, emu.turntable_model)
                for i, c in enumerate(rig.cameras)]
        plan = CapturePlan(angles_deg=list(rig.turntable_deg), settle_s=0.0, image_timeout_s=30,
                           move_timeout_s=10, home_timeout_s=10)
        station = Rig(trig, lights, turn, cams, plan, idle_after_s=0)
        try:
            station.capture(hw_dir, product="SKU-1", calibration=calibration)
        finally:
            station.close()
    assert json.loads((hw_dir / "capture.json").read_text())["status"] == "ok"

    sim_rig, hw_rig = read_rig(sim_dir / "rig.json"), read_rig(hw_dir / "rig.json")
    assert sim_rig == hw_rig == rig.description()
    assert (hw_dir / "rig.json").read_bytes() == (sim_dir / "rig.json").read_bytes()
    for folder in (sim_dir, hw_dir):
        cap = load_capture(folder)
        assert cap.rig == sim_rig and [v.name for v in cap.views] == [v.name for v in rig.views()]


def _sim_calibration(folder: Path, rig) -> Path:
    from sim.rig import write_rig_json

    return write_rig_json(folder / "rig.json", rig, rig.views())
