"""What the job's API and report say is true: overrides checked against the archetype's schema
and cleared, the report's parameters what the model was built from, candidates named with
their probabilities and fits, why a job needs review, a rejected job's own state, approval
only of a model, outputs that exist, reasons without the server's paths."""
from __future__ import annotations

import io
import json
from pathlib import Path

import pytest
import trimesh

from tests.station.reviewstages import make_job, review_settings, run_queued

OUT_OF_RANGE = {"height": 400.0, "squareness": 6.0, "width_0": 80.0, "depth_0": 60.0}
CLASSIFIED = [("040103", 0.55), ("040101", 0.02), (None, 0.1)]
FITS = [{"archetype": "040103", "p": 0.55, "rms_mm": 0.45, "profile_rms_mm": 0.4, "top_rms_mm": 0.2},
        {"archetype": "040101", "p": 0.02, "rms_mm": 0.12, "profile_rms_mm": 0.1, "top_rms_mm": 0.07},
        {"archetype": None, "p": 0.1, "skipped": "not catalogable"}]


@pytest.fixture
def station(tmp_path, product_mesh, monkeypatch):
    from tests.station.conftest import Station

    for var in ("STATION_TOKEN", "STATION_HOST", "STATION_DATA_DIR", "STATION_DATABASE_URL"):
        monkeypatch.delenv(var, raising=False)
    st = Station(review_settings(tmp_path, product_mesh))
    yield st
    st.close()


def _folder(station, jid: int) -> Path:
    return Path(station.store.get(jid).folder)


def _strict_json(path: Path):
    def refuse(name):
        raise ValueError(f"{path.name} holds {name}: not standard JSON")
    return json.loads(path.read_text(), parse_constant=refuse)


def test_overrides_are_checked_against_the_jobs_archetype(station):
    job = make_job(station, measured=OUT_OF_RANGE)
    jid, c = job["id"], station.client
    assert job["archetype"] == "040101" and job["state"] == "needs_review"
    url = f"/api/v1/jobs/{jid}/override"
    for body, field, words in [({"height": -50}, "height", "out of range"), ({"height": True}, "height", "number"),
                               ({"height": "tall"}, "height", "number"),
                               ({"frobnicate": 3}, "frobnicate", "no such parameter"),
                               ({"depth_0": 100.0}, "depth_0", "no deeper than width_0")]:
        r = c.post(url, json={"parameters": body})
        assert r.status_code == 422, (body, r.text)
        assert field in r.json()["detail"] and words in r.json()["detail"], r.json()["detail"]
    for raw in (b'{"parameters": {"height": Infinity}}', b'{"parameters": {"height": NaN}}'):
        r = c.post(url, content=raw, headers={"content-type": "application/json"})
        assert r.status_code == 422 and "height" in r.json()["detail"], r.text
    assert not (_folder(station, jid) / "overrides.json").exists()        # nothing refused was kept
    assert station.store.get(jid).state == "needs_review"
    # the measured values out of range (height, squareness) do not stop an edit of another one
    r = c.post(url, json={"parameters": {"width_0": 90}})
    assert r.status_code == 200 and r.json()["state"] == "queued", r.text
    ov = _strict_json(_folder(station, jid) / "overrides.json")
    assert ov["parameters"] == {"width_0": 90.0} and "archetype" not in ov
    # a job without an archetype has nothing to check parameters against
    nc = make_job(station, sku="REV-NC", archetype=None, classified=[(None, 0.8)])
    r = c.post(f"/api/v1/jobs/{nc['id']}/override", json={"parameters": {"height": 100}})
    assert r.status_code == 422 and "archetype" in r.json()["detail"]


def test_a_bad_override_never_fails_the_job_and_can_be_cleared(station):
    job = make_job(station)
    jid, c, folder = job["id"], station.client, _folder(station, job["id"])
    # overrides written before they were checked: an unknown name and a non-standard Infinity
    (folder / "overrides.json").write_text('{"parameters": {"frobnicate": 3, "height": Infinity, "width_0": 66}}')
    assert c.post(f"/api/v1/jobs/{jid}/rerun", json={"stage": "model"}).status_code == 200
    job = run_queued(station, jid)
    assert job["state"] in ("done", "needs_review"), job["error"]
    rep = job["report"]
    assert rep["parameters"]["width_0"] == 66.0 and rep["parameter_sources"]["width_0"] == "operator"
    notes = " ".join(rep["warnings"])
    assert "frobnicate" in notes and "not applied" in notes and "height" in notes
    assert rep["overrides"]["parameters"] == {"frobnicate": 3, "height": "inf", "width_0": 66}
    _strict_json(folder / "report.json")                                   # the report stays standard JSON
    r = c.delete(f"/api/v1/jobs/{jid}/override")
    assert r.status_code == 200 and r.json()["state"] == "queued" and r.json()["next_stage"] == "model", r.text
    assert c.delete(f"/api/v1/jobs/{jid}/override").status_code == 409          # queued: wait
    assert not (folder / "overrides.json").exists()
    job = run_queued(station, jid)
    assert job["state"] == "done" and job["report"]["overrides"] is None
    assert set(job["report"]["parameter_sources"].values()) == {"measured"}
    assert job["report"]["parameters"]["width_0"] == 70.0                         # the measured value again
    r = c.delete(f"/api/v1/jobs/{jid}/override")
    assert r.status_code == 409 and "no overrides" in r.json()["detail"]
    # an operator's archetype is measured again when cleared
    assert c.post(f"/api/v1/jobs/{jid}/override", json={"archetype": "040103"}).json()["next_stage"] == "measure"
    run_queued(station, jid)
    assert c.delete(f"/api/v1/jobs/{jid}/override").json()["next_stage"] == "measure"


def test_the_report_says_what_the_model_was_built_from(station):
    job = make_job(station, measured=OUT_OF_RANGE)
    jid, c = job["id"], station.client
    rep = job["report"]
    assert rep["measured_parameters"] == OUT_OF_RANGE
    assert rep["parameter_sources"]["squareness"] == "adjusted" and rep["parameters"]["squareness"] == 5.0
    assert rep["parameter_sources"]["height"] == "measured" and rep["parameters"]["height"] == 400.0
    assert c.post(f"/api/v1/jobs/{jid}/override", json={"parameters": {"height": 150}}).status_code == 200
    job = run_queued(station, jid)
    rep = job["report"]
    assert rep["parameters"]["height"] == 150.0 and rep["parameter_sources"]["height"] == "operator"
    assert rep["measured_parameters"]["height"] == 400.0 and rep["overrides"]["parameters"] == {"height": 150.0}
    assert rep["parameter_sources"]["width_0"] == "measured"
    stl = c.get(f"/api/v1/jobs/{jid}/outputs/stl").content
    assert trimesh.load(io.BytesIO(stl), file_type="stl").extents[2] == pytest.approx(150.0, abs=0.01)
    built = json.loads((_folder(station, jid) / "model" / "stage.json").read_text())["results"]
    assert built["operator_parameters"] == {"height": 150.0}


def test_a_remodel_with_overrides_builds_from_the_given_values_in_the_job_folder(station, monkeypatch):
    import pipeline.model as M
    from pipeline.stage import write_json

    job = make_job(station, measured={"height": 400.0, "squareness": 2.0, "width_0": 80.0, "depth_0": 80.0})
    jid, c, folder = job["id"], station.client, _folder(station, job["id"])
    # measured as a rotational product whose revolved profile is 400 mm tall: the override must
    # not be lost to the profile
    doc = json.loads((folder / "measure" / "measurements.json").read_text())
    doc.update(rotational=True, profile=[[40.0, 0.0], [40.0, 400.0]])
    (folder / "measure" / "measurements.json").write_text(json.dumps(doc))
    calls = []
    build = M.build_model

    def spy(job_dir, config=None, parameters=None):
        calls.append((Path(job_dir), sorted(p.name for p in Path(job_dir).iterdir()), parameters))
        return build(job_dir, config, parameters=parameters)

    monkeypatch.setattr(M, "build_model", spy)
    assert c.post(f"/api/v1/jobs/{jid}/override", json={"parameters": {"height": 150}}).status_code == 200
    job = run_queued(station, jid)
    assert job["state"] in ("done", "needs_review"), job["error"]
    # the builder ran on the stage's own folder, given the values: no shadow job folder
    assert len(calls) == 1 and calls[0][2] == {"height": 150.0}, calls
    run_dir, entries, _ = calls[0]
    assert ".override" not in entries and run_dir.parent == folder and run_dir.name.startswith(".model.tmp-")
    assert not list(folder.rglob(".override"))
    model = json.loads((folder / "model" / "model.json").read_text())
    assert model["parameters"]["height"] == pytest.approx(150.0, abs=0.01) and "profile_points" not in model["parameters"]
    assert model["overridden"] == ["height"]
    mesh = trimesh.load(folder / "model" / "model.stl", force="mesh")
    assert mesh.extents[2] == pytest.approx(150.0, abs=0.01)
    st = json.loads((folder / "model" / "stage.json").read_text())
    assert st["results"]["operator_parameters"] == {"height": 150.0} and st["inputs"]["parameters"] == {"height": 150.0}
    assert job["report"]["parameters"]["height"] == 150.0 and job["report"]["parameter_sources"]["height"] == "operator"
    assert job["report"]["model_from"] == "parameters"


def test_candidates_are_named_with_probability_and_fit_and_the_choice_says_why(station):
    job = make_job(station, measured=OUT_OF_RANGE, classified=CLASSIFIED, fits=FITS, choice_p=0.7,
                   confidence={"family": 0.9, "archetype": 0.55})
    rep = job["report"]
    by = {c["archetype"]: c for c in rep["candidates"]}
    assert by["040101"]["name"] == "linear bottle, 1 profile, flat top" and by["040101"]["chosen"] is True
    assert by["040101"]["p"] == 0.02 and by["040101"]["rms_mm"] == 0.12 and by["040101"]["choice_p"] == 0.7
    assert by["040103"]["name"] == "linear bottle, 1 profile, domed top" and by["040103"]["chosen"] is False
    assert by[None]["name"] == "not catalogable"
    assert rep["choice"]["by"] == "measurement" and "040103" in rep["choice"]["reason"]
    assert "fits the silhouettes better" in rep["choice"]["reason"]
    texts = [n["text"] for n in rep["review_notes"]]
    assert any("classifier is not sure" in t and "0.55" in t for t in texts), texts
    assert any("height = 400.000 mm is out of its range [60, 320] mm" == t for t in texts), texts
    assert any("fits the silhouettes better than the classifier's 040103" in t for t in texts), texts
    assert any("unsure" in t and "0.70" in t for t in texts), texts


def test_rejected_is_its_own_state_and_only_a_model_is_approved(station):
    c = station.client
    job = make_job(station)
    jid = job["id"]
    assert job["state"] == "done" and "step" not in job["report"]["outputs"]
    r = c.post(f"/api/v1/jobs/{jid}/review", json={"decision": "reject", "note": "label side wrong"})
    assert r.status_code == 200 and r.json()["state"] == "rejected" and r.json()["review"] == "rejected"
    assert c.get("/api/v1/jobs?state=rejected").json()["total"] == 1
    assert c.get("/api/v1/jobs").json()["counts"]["rejected"] == 1
    assert c.post(f"/api/v1/jobs/{jid}/review", json={"decision": "reject"}).status_code == 200
    r = c.post(f"/api/v1/jobs/{jid}/review", json={"decision": "approve"})
    assert r.status_code == 200 and r.json()["state"] == "done"
    nc = make_job(station, sku="REV-NC", archetype=None, classified=[(None, 0.9)])
    assert nc["state"] == "needs_review" and nc["report"]["outputs"] == {}
    assert any("not catalogable" in n["text"] for n in nc["report"]["review_notes"])
    r = c.post(f"/api/v1/jobs/{nc['id']}/review", json={"decision": "approve"})
    assert r.status_code == 409 and "no model to approve" in r.json()["detail"] and "not catalogable" in r.json()["detail"]
    assert c.get(f"/api/v1/jobs/{nc['id']}").json()["state"] == "needs_review"
    r = c.post(f"/api/v1/jobs/{nc['id']}/review", json={"decision": "reject"})
    assert r.json()["state"] == "rejected"
    up = make_job(station, sku="REV-UP", source="upload")
    r = c.post(f"/api/v1/jobs/{up['id']}/rerun", json={"stage": "capture"})
    assert r.status_code == 409 and "uploaded" in r.json()["detail"]


def test_report_lists_only_outputs_that_exist(tmp_path):
    from pipeline.stage import open_stage
    from station.stages import Stage, compose_report

    with open_stage(tmp_path, "model", {}, None) as st:
        (st.dir / "model.glb").write_bytes(b"glTF")
        st.outputs.update({"glb": "model.glb", "step": "model.step", "stl": "model.stl"})
    rep = compose_report(tmp_path, [Stage("model", "modeling", lambda d, s: None)])
    assert rep["outputs"] == {"glb": "model/model.glb"}


def test_reasons_name_paths_relative_to_the_job_folder(station):
    from station.stages import relative_paths, stage_failure

    job = make_job(station, run=False)
    jid, folder = job["id"], _folder(station, job["id"])
    (folder / "fail-measure").write_text("")
    job = run_queued(station, jid)
    assert job["state"] == "failed" and job["failed_stage"] == "measure"
    assert job["error"] == "measure: views/views.json is missing: the views stage of the job folder wrote none", job["error"]
    assert str(folder) not in json.dumps(job["report"]["error"]["message"])
    assert station.client.get("/api/v1/jobs").json()["jobs"][0]["error"] == job["error"]
    # a reason stored with the server's path is shown relative to the job folder
    station.store.update(jid, error=f"model: {folder}/measure/measurements.json is missing")
    assert station.client.get(f"/api/v1/jobs/{jid}").json()["error"] == "model: measure/measurements.json is missing"
    exc = FileNotFoundError(f"[Errno 2] No such file: '{folder}/capture/rig.json'")
    assert stage_failure("reconstruct", exc).record["message"] == "FileNotFoundError: [Errno 2] No such file: 'capture/rig.json'"
    assert relative_paths(f"in {folder}.") == "in the job folder."
    assert relative_paths("/usr/lib/python3/x.py") == "/usr/lib/python3/x.py"


def test_the_service_floor_on_confidence_reads_the_catalogable_decision_alone(tmp_path, product_mesh, monkeypatch):
    """A catalogable product's first and second levels are the measure stage's to weigh: the
    worker's review_confidence floor sends a job to review on the catalogable decision alone."""
    from tests.station.conftest import Station

    for var in ("STATION_TOKEN", "STATION_HOST", "STATION_DATA_DIR", "STATION_DATABASE_URL"):
        monkeypatch.delenv(var, raising=False)
    st = Station(review_settings(tmp_path, product_mesh, review_confidence=0.9))
    try:
        sure = make_job(st, sku="SURE", confidence={"catalogable": 0.99, "first_level": 0.85, "second_level": 0.85})
        unsure = make_job(st, sku="UNSURE", confidence={"catalogable": 0.85, "first_level": 0.99, "second_level": 0.99})
        assert sure["state"] == "done", sure
        assert unsure["state"] == "needs_review", unsure
    finally:
        st.close()
