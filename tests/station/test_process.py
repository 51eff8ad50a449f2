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


@pytest.fixture(scope="module")
def processed(capture, tmp_path_factory) -> Path:
    job = tmp_path_factory.mktemp("processed") / "job"
    r = station("process", str(capture), "--out", str(job), "--archetype", "020101")
    assert r.returncode == 0, r.stderr
    return job


def _remodel_with(processed: Path, tmp_path: Path, **changes) -> Path:
    """A copy of the processed job whose measurements are changed, its model and validation gone."""
    import shutil

    job = tmp_path / "job"
    shutil.copytree(processed, job, symlinks=True)
    for d in ("model", "validate"):
        shutil.rmtree(job / d)
    (job / "report.json").unlink()
    doc = json.loads((job / "measure" / "measurements.json").read_text())
    doc.update(changes)
    (job / "measure" / "measurements.json").write_text(json.dumps(doc))
    return job


def test_a_product_the_cad_kernel_cannot_build_gets_a_report_not_a_traceback(processed, capture, tmp_path):
    """A diverged fit (no finite value) cannot be built at the measured nor the nearest valid
    parameters, and no other candidate was measured: the chain ends with report.json naming the
    model stage's error, exit 1, and no traceback."""
    doc = json.loads((processed / "measure" / "measurements.json").read_text())
    job = _remodel_with(processed, tmp_path, parameters={**doc["parameters"], "depth": float("nan")})
    r = station("process", str(capture), "--out", str(job), "--archetype", "020101")
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout
    assert "model: " in r.stderr and "no value for depth" in r.stderr and "report.json" in r.stderr
    report = json.loads((job / "report.json").read_text())
    assert report["failed_stage"] == "model" and report["needs_review"] is True
    assert report["error"]["stage"] == "model" and "depth" in report["error"]["message"]
    assert "traceback" not in report["error"]  # the pipeline's own error: its message says it all
    # what was found before the failure is kept in the report
    assert report["archetype"] == "020101" and set(report["parameters"]) >= {"width", "height"}
    assert not (job / "model" / "stage.json").exists()


def test_a_profile_the_kernel_cannot_revolve_is_built_from_the_parameters(processed, capture, tmp_path):
    """A rotational product whose measured profile crosses itself (a figurine's outline) is built
    from its archetype's parameters instead, with a warning; the model is a closed solid."""
    import catalog

    params = catalog.get("040101").defaults()
    crossing = [[10.0, 0.0], [30.0, 40.0], [5.0, 40.0], [25.0, 30.0], [12.0, 100.0]]
    job = _remodel_with(processed, tmp_path, archetype="040101", rotational=True, profile=crossing,
                        parameters=params)
    with pytest.raises(catalog.BuildError):
        catalog.revolve(crossing)
    r = station("process", str(capture), "--out", str(job), "--archetype", "020101")
    assert r.returncode == 0, r.stderr
    report = json.loads((job / "report.json").read_text())
    assert "error" not in report
    assert any("cannot be revolved" in w for w in report["warnings"]), report["warnings"]
    stl = trimesh.load(job / report["outputs"]["stl"])
    assert stl.is_watertight
    assert np.isclose(stl.extents[2], params["height"], atol=0.1)
    assert (job / report["outputs"]["step"]).stat().st_size > 0


def test_a_build_failure_falls_back_to_the_next_measured_candidate():
    """The chosen candidate cannot be built: the next candidate the measure stage measured is,
    and the warning names both; with nothing buildable the error names every failure."""
    import catalog
    from pipeline.model import ModelError, model_with_fallbacks

    box = catalog.get("020101").defaults()
    bottle = catalog.get("040101").defaults()
    chosen = {"archetype": "020101", "rotational": False, "parameters": {**box, "width": float("nan")}}
    other = {"archetype": "040101", "rotational": False, "parameters": bottle}
    model, notes, built = model_with_fallbacks(chosen, [other], solid=False)
    assert built is other and model.code == "040101"
    assert "020101 could not be built" in notes[0] and "040101" in notes[0]
    assert np.isclose(model.mesh.extents[2], bottle["height"], atol=0.1)
    with pytest.raises(ModelError, match="020101: .*width.*; 040101: .*height"):
        model_with_fallbacks(chosen, [{**other, "parameters": {**bottle, "height": float("inf")}}], solid=False)


@pytest.mark.parametrize("table, named", [
    ("[pipeline.measure]\nfrobnicate = 1\n", "[pipeline.measure]: unknown option 'frobnicate'"),
    ('[pipeline.reconstruct]\nvoxel_mm = "fine"\n', "[pipeline.reconstruct].voxel_mm = 'fine': expected a number"),
    ("[pipeline.reconstruct]\nvoxel_mm = 50.0\n", "[pipeline.reconstruct]: ReconstructConfig.voxel_mm = 50.0 is out of range"),
    ("[pipeline.reconstruct.segment]\nnosuch = true\n", "[pipeline.reconstruct].segment: unknown option 'nosuch'"),
    ("[pipeline.nosuch]\nx = 1\n", "[pipeline.nosuch]: no such stage; the stages are capture, reconstruct"),
    ("[pipeline.capture]\nx = 1\n", "[pipeline.capture]: the capture stage takes no options"),
    ("[pipeline.model]\nlods = [5000, 0]\n", "ModelConfig.lods = (5000, 0): expected at most 8 whole triangle budgets"),
])
def test_process_config_is_checked_before_any_stage(capture, tmp_path, table, named):
    cfg = tmp_path / "station.toml"
    cfg.write_text(table)
    job = tmp_path / "job"
    r = station("process", str(capture), "--out", str(job), "--config", str(cfg))
    assert r.returncode == 2 and named in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (job / "reconstruct").exists()


def test_a_wrong_pipeline_option_stops_the_station_at_start(tmp_path):
    from station.config import load_settings
    from station.errors import SettingsError

    with pytest.raises(SettingsError, match=r"\[pipeline.classify\].*expected true or false"):
        load_settings(data_dir=tmp_path, pipeline={"classify": {"family_candidates": "yes"}}).check()


def test_process_config_options_reach_the_stage_and_are_recorded(capture, tmp_path, monkeypatch):
    """The options of --config are those the stage runs with, recorded in its stage.json (the
    chain stopped after reconstruct to keep the test short)."""
    import station.stages as stages
    from station.process import process_capture

    monkeypatch.setattr(stages, "STAGES", [s for s in stages.STAGES if s.name in ("capture", "reconstruct")])
    process_capture(capture, tmp_path / "job", None, pipeline={"reconstruct": {"voxel_mm": 2.5}})
    doc = json.loads((tmp_path / "job" / "reconstruct" / "stage.json").read_text())
    assert doc["config"]["voxel_mm"] == 2.5 and doc["config"]["mode"] == "calibrated"
