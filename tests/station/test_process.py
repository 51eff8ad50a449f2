"""`station process` end to end on a small simulated capture."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh


def station(*args):
    return subprocess.run([sys.executable, "-m", "station", *args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cap") / "capture"
    r = station("sim", "capture", "--archetype", "020101", "--set", "width=110", "--set", "depth=60",
                "--set", "height=150", "--rig", "ci", "--width", "480", "--height", "360", "--seed", "5",
                "--out", str(out))
    assert r.returncode == 0, r.stderr
    return out


def test_process_writes_report_and_outputs(capture, tmp_path):
    job = tmp_path / "job"
    r = station("process", str(capture), "--out", str(job), "--archetype", "020101", "--json")
    assert r.returncode == 0, r.stderr
    report = json.loads((job / "report.json").read_text())
    for key in ("catalogable", "archetype", "rotational", "confidence", "parameters", "pose_in_rig",
                "outputs", "mesh", "timings_s", "warnings"):
        assert key in report, key
    assert report["archetype"] == "020101"
    assert set(report["parameters"]) == {"width", "depth", "height"}
    for key in ("step", "glb", "obj", "stl"):
        assert (job / report["outputs"][key]).stat().st_size > 0
    assert (job / report["outputs"]["views"] / "views.json").is_file()
    assert np.asarray(report["pose_in_rig"]).shape == (4, 4)
    assert report["timings_s"]["total"] > 0
    # the model is the archetype at the reported parameters, in mm
    stl = trimesh.load(job / report["outputs"]["stl"])
    p = report["parameters"]
    assert np.allclose(sorted(stl.extents), sorted([p["width"], p["depth"], p["height"]]), atol=0.1)
    # ground truth exists for a simulated capture: the validation ran
    val = json.loads((job / "validate" / "validation.json").read_text())
    assert val["vertices"] > 0 and np.isfinite(val["mean_mm"])
    # a finished job folder resumes without redoing anything
    r2 = station("process", str(capture), "--out", str(job), "--archetype", "020101")
    assert r2.returncode == 0 and "reconstruct ..." not in r2.stderr


def test_process_bad_input(tmp_path):
    r = station("process", str(tmp_path), "--out", str(tmp_path / "job"))
    assert r.returncode == 2 and "not a capture folder" in r.stderr
    r = station("process", str(tmp_path), "--out", str(tmp_path / "job"), "--mode", "fast")
    assert r.returncode == 2 and "mode must be one of" in r.stderr


def test_process_unknown_archetype(capture, tmp_path):
    r = station("process", str(capture), "--out", str(tmp_path / "job"), "--archetype", "029999")
    assert r.returncode == 2 and "nearest valid codes" in r.stderr
