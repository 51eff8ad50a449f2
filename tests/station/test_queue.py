"""The job queue on the simulated rig: capture -> done, faults, retry, restart-resume, 20 in a row."""
from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import cv2
import pytest

N_CAMERAS = 25          # the sim's "ci" rig: three rings of eight and a top camera, one turntable position


def test_capture_reaches_done_with_report_and_outputs(station):
    station.start_worker()
    r = station.client.post("/api/v1/captures", json={"sku": "SKU-0001", "name": "tin can"})
    assert r.status_code == 202, r.text
    job = station.wait(r.json()["id"])
    assert job["state"] == "done", job
    folder = Path(station.store.get(job["id"]).folder)
    images = sorted((folder / "capture" / "images").glob("*.png"))
    assert len(images) == N_CAMERAS
    img = cv2.imread(str(images[0]))
    assert img.shape == (240, 320, 3) and img.std() > 5          # a rendered view, not a blank frame
    from pipeline.reconstruct.capture import FRAMES

    misses = FRAMES.misses
    for p in images:   # the capture handed its frames on: the stages after it decode none of them
        assert (FRAMES.read(p) == cv2.imread(str(p))[:, :, ::-1]).all()
    assert FRAMES.misses == misses
    meta = json.loads((folder / "capture" / "capture.json").read_text())
    assert meta["status"] == "ok" and meta["product"]["sku"] == "SKU-0001"
    assert (folder / "capture" / "rig.json").is_file()
    rep = job["report"]
    assert rep["archetype"] == "040101" and rep["parameters"] == {"height": 120.0, "squareness": 2.0, "width_0": 80.0, "depth_0": 80.0}
    assert rep["confidence"] == {"family": 0.93, "archetype": 0.88}
    assert set(rep["outputs"]) >= {"glb", "stl", "obj", "views"}
    assert rep["timings_s"]["total"] > 0 and set(job["timings_s"]) == {"capture", "reconstruct", "classify", "model", "views"}
    assert len(job["files"]["images"]) == N_CAMERAS and len(job["files"]["views"]) == 6
    glb = station.client.get(f"/api/v1/jobs/{job['id']}/outputs/glb")
    assert glb.status_code == 200 and glb.content[:4] == b"glTF"
    stl = station.client.get(f"/api/v1/jobs/{job['id']}/outputs/stl")
    assert stl.status_code == 200 and len(stl.content) == 84 + 50 * rep["mesh"]["triangles"]
    assert station.client.get(f"/api/v1/jobs/{job['id']}/outputs/step").status_code == 404
    z = station.client.get(f"/api/v1/jobs/{job['id']}/outputs/zip")
    assert z.status_code == 200
    names = zipfile.ZipFile(io.BytesIO(z.content)).namelist()
    assert sum(n.endswith(".png") and "/capture/images/" in n for n in names) == N_CAMERAS
    assert any(n.endswith("/report.json") for n in names)
    f = station.client.get(f"/api/v1/jobs/{job['id']}/files/capture/images/c00_t00.png")
    assert f.status_code == 200 and f.content == (folder / "capture/images/c00_t00.png").read_bytes()
    escape = station.client.get(f"/api/v1/jobs/{job['id']}/files/capture/..%2F..%2F..%2Fstation.db")
    assert escape.status_code == 404 and "not a file of this job" in escape.json()["detail"]
    devs = station.client.get("/api/v1/devices").json()
    names = {d["name"]: d for d in devs["devices"]}
    assert names["trigger box"]["ok"] and names["light controller"]["ok"] and names["turntable"]["ok"]
    assert sum(d["kind"] == "camera" for d in devs["devices"]) == N_CAMERAS


def test_a_stage_that_fails_leaves_a_report_naming_it(tmp_path, product_mesh):
    """A fault in a stage after the capture: the job is failed with the stage and the error as
    its reason, and report.json keeps what the stages before it found, the error named (the
    traceback only in the report's error record, for the developers)."""
    from tests.station.conftest import Station, make_settings

    st = Station(make_settings(tmp_path, product_mesh, stages="tests.station.fakestages:FAILING_MODEL"))
    try:
        st.start_worker()
        jid = st.client.post("/api/v1/captures", json={"sku": "SKU-FAIL"}).json()["id"]
        job = st.wait(jid)
        assert job["state"] == "failed" and job["failed_stage"] == "model"
        assert job["error"] == "model: ZeroDivisionError: float division by zero"
        rep = json.loads((Path(st.store.get(jid).folder) / "report.json").read_text())
        assert rep["failed_stage"] == "model" and rep["needs_review"] is True
        assert rep["error"]["message"] == "ZeroDivisionError: float division by zero"
        assert any("ZeroDivisionError" in line for line in rep["error"]["traceback"])
        assert rep["archetype"] == "040101"          # the classification before the failure is kept
        assert (Path(st.store.get(jid).folder) / "capture" / "capture.json").is_file()
    finally:
        st.close()


def test_a_worker_that_only_captures_keeps_no_frames(station):
    from station.rig import backend

    station.start_worker("capture")
    jid = station.client.post("/api/v1/captures", json={"sku": "SKU-CAP"}).json()["id"]
    t_end = time.monotonic() + 60
    while "capture" not in (station.client.get(f"/api/v1/jobs/{jid}").json().get("timings_s") or {}):
        assert time.monotonic() < t_end, "the capture did not finish"
        time.sleep(0.05)
    job = station.client.get(f"/api/v1/jobs/{jid}").json()
    assert job["state"] == "queued" and job["next_stage"] == "reconstruct"   # left for a processing worker
    assert backend(station.settings).keep_frames is False


def test_device_fault_fails_with_device_named_and_retry_succeeds(station):
    from station.rig import backend

    rig = backend(station.settings)
    rig.emulated.light_model.silent = True            # the light controller stops answering
    station.start_worker()
    jid = station.client.post("/api/v1/captures", json={"sku": "SKU-F"}).json()["id"]
    job = station.wait(jid)
    assert job["state"] == "failed" and job["failed_stage"] == "capture"
    assert "light controller" in job["failed_device"] and "light controller" in job["error"]
    assert job["next_stage"] == "capture"
    assert station.client.post(f"/api/v1/jobs/{jid}/rerun", json={"stage": "nope"}).status_code == 422
    rig.emulated.light_model.silent = False
    r = station.client.post(f"/api/v1/jobs/{jid}/retry")
    assert r.status_code == 200 and r.json()["state"] == "queued" and r.json()["attempts"] == 1
    job = station.wait(jid)
    assert job["state"] == "done" and job["error"] is None and job["failed_device"] is None
    assert station.client.post(f"/api/v1/jobs/{jid}/retry").status_code == 409   # only failed jobs


def test_camera_fault_keeps_the_views_it_got(station):
    from station.rig import backend

    rig = backend(station.settings)
    rig.camera_faults.add("c03")
    station.start_worker()
    jid = station.client.post("/api/v1/captures", json={"sku": "SKU-C"}).json()["id"]
    job = station.wait(jid)
    assert job["state"] == "failed" and "c03" in job["failed_device"]
    folder = Path(station.store.get(jid).folder)
    kept = sorted(p.name for p in (folder / "capture-failed-1" / "images").glob("*.png"))
    assert len(kept) == N_CAMERAS - 1 and "c03_t00.png" not in kept
    assert json.loads((folder / "capture-failed-1" / "capture.json").read_text())["status"] == "failed"
    rig.camera_faults.clear()
    station.client.post(f"/api/v1/jobs/{jid}/retry")
    assert station.wait(jid)["state"] == "done"
    assert (folder / "capture-failed-1").is_dir()          # a failed capture is never thrown away


def test_twenty_captures_queued_at_once_finish_in_order(tmp_path, product_mesh):
    from tests.station.conftest import Station, make_settings

    station = Station(make_settings(tmp_path, product_mesh, sim={"preset": "ci", "width": 160, "height": 120,
                                                                 "product": str(product_mesh), "truth": False}))
    try:
        _twenty(station)
    finally:
        station.close()


def _twenty(station):
    ids = [station.client.post("/api/v1/captures", json={"sku": f"BATCH-{i:02d}"}).json()["id"] for i in range(20)]
    assert ids == sorted(ids) and len(set(ids)) == 20
    station.start_worker()
    t_end = time.monotonic() + 150
    while time.monotonic() < t_end:
        counts = station.client.get("/api/v1/jobs?limit=1").json()["counts"]
        if counts["done"] + counts["failed"] + counts["needs_review"] == 20:
            break
        time.sleep(0.2)
    jobs = station.client.get("/api/v1/jobs?order=oldest&limit=100").json()
    assert jobs["total"] == 20 and [j["state"] for j in jobs["jobs"]] == ["done"] * 20
    assert [j["id"] for j in jobs["jobs"]] == ids
    finished = [j["finished_at"] for j in jobs["jobs"]]
    assert finished == sorted(finished)
    for j in jobs["jobs"]:
        folder = Path(station.store.get(j["id"]).folder)
        assert len(list((folder / "capture" / "images").glob("*.png"))) == N_CAMERAS
        assert cv2.imread(str(folder / "capture" / "images" / "c24_t00.png")).shape == (120, 160, 3)
        assert json.loads((folder / "capture" / "capture.json").read_text())["product"]["sku"] == j["sku"]


def test_a_dead_workers_job_is_taken_over_after_its_lease(station):
    """A job whose worker stopped heartbeating is resumed by another worker; a live one is not."""
    from station.worker import Worker

    jid = station.client.post("/api/v1/captures", json={"sku": "SKU-L"}).json()["id"]
    w = Worker(station.settings, station.store, "all")
    assert w.run_once() and station.client.get(f"/api/v1/jobs/{jid}").json()["state"] == "done"
    folder = Path(station.store.get(jid).folder)
    before = (folder / "capture" / "capture.json").read_bytes()
    import shutil

    shutil.rmtree(folder / "model")
    shutil.rmtree(folder / "views")
    (folder / ".model.tmp-crashed").mkdir()                 # what a stage killed mid-way leaves
    station.store.update(jid, state="modeling", next_stage="model", worker="other:1", heartbeat_at=time.time())
    assert station.store.claim("me", capture=False, lease_s=station.settings.lease_s) is None   # still alive
    station.store.update(jid, heartbeat_at=time.time() - 2 * station.settings.lease_s)
    assert w.run_once()
    job = station.client.get(f"/api/v1/jobs/{jid}").json()
    assert job["state"] == "done" and (folder / "model" / "model.glb").is_file()
    assert (folder / "capture" / "capture.json").read_bytes() == before      # resumed, not captured again
    assert not (folder / ".model.tmp-crashed").exists()


def test_serve_startup_requeues_interrupted_jobs(station):
    jid = station.client.post("/api/v1/captures", json={"sku": "SKU-I"}).json()["id"]
    station.store.update(jid, state="modeling", worker="gone:1", heartbeat_at=time.time())
    assert station.store.requeue_orphans() == 1
    assert station.client.get(f"/api/v1/jobs/{jid}").json()["state"] == "queued"


def test_override_remodels_and_review(station):
    station.start_worker()
    jid = station.client.post("/api/v1/captures", json={"sku": "SKU-O"}).json()["id"]
    job = station.wait(jid)
    folder = Path(station.store.get(jid).folder)
    before = (folder / "classify" / "stage.json").read_bytes()
    bad = station.client.post(f"/api/v1/jobs/{jid}/override", json={"archetype": "12"})
    assert bad.status_code == 422 and "six-digit" in bad.json()["detail"]
    bad = station.client.post(f"/api/v1/jobs/{jid}/override", json={"archetype": "040101", "parameters": {"width_0": 5.0}})
    assert bad.status_code == 422 and "out of range" in bad.json()["detail"] and "[24.0, 150.0]" in bad.json()["detail"]
    r = station.client.post(f"/api/v1/jobs/{jid}/override", json={"parameters": {"width_0": 66.0}})
    assert r.status_code == 200, r.text
    job = station.wait(jid)
    assert job["state"] == "done" and job["report"]["parameters"]["width_0"] == 66.0
    assert (folder / "classify" / "stage.json").read_bytes() == before       # earlier stages kept
    stl = station.client.get(f"/api/v1/jobs/{jid}/outputs/stl").content
    import trimesh

    m = trimesh.load(io.BytesIO(stl), file_type="stl")
    assert m.extents[0] == pytest.approx(66.0, abs=0.5)
    r = station.client.post(f"/api/v1/jobs/{jid}/review", json={"decision": "reject", "note": "label side wrong"})
    assert r.json()["state"] == "rejected" and r.json()["review"] == "rejected"
    r = station.client.post(f"/api/v1/jobs/{jid}/review", json={"decision": "approve"})
    assert r.json()["state"] == "done" and r.json()["review"] == "approved"
    assert station.client.post(f"/api/v1/jobs/{jid}/review", json={"decision": "maybe"}).status_code == 422


def test_estop_turns_lights_off_and_refuses_captures(station):
    from station.rig import backend

    rig = backend(station.settings)
    rig.lights.set_levels([0.8] * len(rig.rig.lights))
    station.start_worker()
    r = station.client.post("/api/v1/rig/estop", json={"reason": "hand in the rig"})
    assert r.status_code == 200
    t_end = time.monotonic() + 10
    while any(rig.emulated.light_model.levels()) and time.monotonic() < t_end:
        time.sleep(0.05)
    assert not any(rig.emulated.light_model.levels())
    r = station.client.post("/api/v1/captures", json={"sku": "SKU-E"})
    assert r.status_code == 409 and "e-stop" in r.json()["detail"]
    assert station.client.get("/api/v1/jobs").json()["total"] == 0
    assert station.client.get("/api/v1/health").json()["estop"]["reason"] == "hand in the rig"
    assert station.client.delete("/api/v1/rig/estop").status_code == 200
    jid = station.client.post("/api/v1/captures", json={"sku": "SKU-E"}).json()["id"]
    assert station.wait(jid)["state"] == "done"


def test_estop_during_a_capture_fails_it_and_keeps_it(station):
    from station.rig import backend

    rig = backend(station.settings)
    fired = []

    def engage(channel, seq, t):             # the operator hits the e-stop as the rig fires
        if not fired:
            fired.append(seq)
            station.store.set_flag("estop", {"reason": "test"})

    rig.emulated.trigger_model.add_fire_listener(engage)
    try:
        station.start_worker()
        jid = station.client.post("/api/v1/captures", json={"sku": "SKU-ES"}).json()["id"]
        job = station.wait(jid)
    finally:
        rig.emulated.trigger_model.remove_fire_listener(engage)
    assert job["state"] == "failed" and "e-stop" in job["error"] and job["failed_stage"] == "capture"
    folder = Path(station.store.get(jid).folder)
    assert (folder / "capture-failed-1" / "capture.json").is_file() and not (folder / "capture").exists()
    assert not any(rig.emulated.light_model.levels())
    station.client.delete("/api/v1/rig/estop")
    station.client.post(f"/api/v1/jobs/{jid}/retry")
    assert station.wait(jid)["state"] == "done" and (folder / "capture-failed-1").is_dir()


def test_list_filter_validation_and_events(station):
    for i in range(3):
        station.client.post("/api/v1/captures", json={"sku": f"LIST-{i}"})
    station.store.update(2, state="failed", error="x")
    r = station.client.get("/api/v1/jobs?state=failed").json()
    assert r["total"] == 1 and r["jobs"][0]["id"] == 2
    assert station.client.get("/api/v1/jobs?sku=LIST-1").json()["total"] == 1
    bad = station.client.get("/api/v1/jobs?state=bogus")
    assert bad.status_code == 422 and "bogus" in bad.json()["detail"]
    assert station.client.get("/api/v1/jobs/999").status_code == 404
    assert station.client.get("/api/v1/jobs/999").json()["detail"] == "job 999 does not exist"
    r = station.client.post("/api/v1/captures", json={"sku": "../../etc"})
    assert r.status_code == 422 and "SKU" in r.json()["detail"]
    r = station.client.post("/api/v1/captures", json={"name": "no sku"})
    assert r.status_code == 422 and "sku" in r.json()["detail"]
    body = station.client.get("/api/v1/events?since=0&max_s=0.2").text
    events = [json.loads(line[6:]) for line in body.splitlines() if line.startswith("data: ") and '"sku"' in line]
    assert [e["id"] for e in events] == [1, 3, 2] or sorted(e["id"] for e in events) == [1, 2, 3]
    assert "event: station" in body
    spec = station.client.get("/api/v1/openapi.json").json()
    assert "/api/v1/captures" in spec["paths"] and "/api/v1/jobs/{job_id}/outputs/{kind}" in spec["paths"]


def test_csv_import_worklist(station):
    csv = "sku,name\nA-1,blue tube\nA-2,red box\n"
    r = station.client.post("/api/v1/skus/import", files={"file": ("list.csv", csv, "text/csv")})
    assert r.status_code == 200 and r.json()["imported"] == 2
    assert [w["sku"] for w in r.json()["worklist"]] == ["A-1", "A-2"]
    j = station.client.post("/api/v1/captures", json={"sku": "A-1"}).json()
    assert j["name"] == "blue tube"
    assert [w["sku"] for w in station.client.get("/api/v1/skus/worklist").json()["worklist"]] == ["A-2"]
    r = station.client.post("/api/v1/skus/import", files={"file": ("bad.csv", "sku\n../x\n", "text/csv")})
    assert r.status_code == 422 and "line 2" in r.json()["detail"]


def test_job_list_json_is_the_same_on_every_database(station, monkeypatch):
    """The SQLite fast path (JSON built by SQLite) and the portable path give the same jobs."""
    for i in range(3):
        station.client.post("/api/v1/captures", json={"sku": f"J-{i}"})
    station.store.update(2, state="failed", error='turntable: "STALL"', timings={"capture": 1.25})
    fast, n_fast = station.store.list_json(limit=10)
    monkeypatch.setattr(station.store.engine.dialect, "name", "postgresql")
    slow, n_slow = station.store.list_json(limit=10)
    a, b = [json.loads(x) for x in fast], [json.loads(x) for x in slow]
    assert n_fast == n_slow == 3 and [j["id"] for j in a] == [3, 2, 1]
    for x, y in zip(a, b):
        assert x.pop("updated_ts") == pytest.approx(y.pop("updated_ts"), abs=1e-3)
        for k in ("created_at", "updated_at"):
            assert abs(_ms(x.pop(k)) - _ms(y.pop(k))) <= 1
        assert x == y
    assert a[1]["error"] == 'turntable: "STALL"' and a[1]["timings_s"] == {"capture": 1.25}


def _ms(iso: str) -> int:
    import datetime as dt

    return round(dt.datetime.fromisoformat(iso).timestamp() * 1000)


def test_stopping_worker_hands_the_job_back_between_stages(station):
    hold = station.settings.data_dir / "hold-reconstruct"
    hold.touch()
    jid = station.client.post("/api/v1/captures", json={"sku": "SKU-S"}).json()["id"]
    station.start_worker()
    station.wait(jid, states=("reconstructing",), timeout=60)
    station.stop.set()
    hold.unlink()
    station.threads[0].join(timeout=30)
    job = station.client.get(f"/api/v1/jobs/{jid}").json()
    assert job["state"] == "queued" and job["next_stage"] == "classify" and job["timings_s"]["reconstruct"] >= 0


def test_restart_mid_job_resumes_from_last_finished_stage(settings):
    """A worker process killed mid-stage (a crash, a power cut): the next worker resumes the
    job from its last finished stage; the capture is kept, not taken again."""
    from tests.station.conftest import Station

    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]),
               STATION_DATA_DIR=str(settings.data_dir), STATION_STAGES=settings.stages, STATION_POLL_S="0.05",
               STATION_LEASE_S="1.0", STATION_SIM__PRESET="ci", STATION_SIM__WIDTH="160", STATION_SIM__HEIGHT="120",
               STATION_SIM__PRODUCT=settings.sim.product, STATION_SIM__TRUTH="false")
    st = Station(settings)
    try:
        hold = settings.data_dir / "hold-reconstruct"
        hold.touch()
        jid = st.client.post("/api/v1/captures", json={"sku": "SKU-R"}).json()["id"]
        proc = subprocess.Popen([sys.executable, "-m", "station", "worker", "--role", "all"], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            st.wait(jid, states=("reconstructing", "failed"), timeout=120)
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
        job = st.client.get(f"/api/v1/jobs/{jid}").json()
        assert job["state"] == "reconstructing"             # the worker died inside this stage
        folder = Path(st.store.get(jid).folder)
        capture_json = (folder / "capture" / "capture.json").read_bytes()
        capture_stage = (folder / "capture" / "stage.json").read_bytes()
        assert not (folder / "reconstruct").exists()         # the unfinished stage left no output
        assert list(folder.glob(".reconstruct.tmp-*"))       # only its temporary folder
        hold.unlink()
        st.start_worker()                                    # the restarted worker takes it over
        job = st.wait(jid, timeout=60)
        assert job["state"] == "done"
        assert (folder / "capture" / "capture.json").read_bytes() == capture_json   # not captured again
        assert (folder / "capture" / "stage.json").read_bytes() == capture_stage
        assert len(list((folder / "capture" / "images").glob("*.png"))) == N_CAMERAS
        assert sorted(p.name for p in folder.iterdir()) == ["capture", "classify", "job.json", "model",
                                                            "reconstruct", "report.json", "views"]
    finally:
        st.close()


def test_supervisor_restarts_workers_and_stops_them(tmp_path):
    """`station serve` keeps its workers running and stops them when it stops."""
    from station.cli.serve_cmd import Supervisor
    from station.config import load_settings

    sup = Supervisor(None, load_settings(data_dir=tmp_path, workers=2))
    assert [c[-2:] for c in sup.commands] == [["--role", "capture"], ["--role", "process"], ["--role", "process"]]
    sup.commands = [["sleep", "60"], ["sleep", "60"], ["sleep", "60"]]
    sup.start()
    try:
        first = [p.pid for p in sup.procs]
        sup.procs[1].kill()
        t_end = time.monotonic() + 10
        while sup.procs[1].pid == first[1] and time.monotonic() < t_end:
            time.sleep(0.1)
        assert sup.procs[0].pid == first[0] and sup.procs[1].pid != first[1] and sup.procs[1].poll() is None
        assert sup.procs[2].pid == first[2]
    finally:
        sup.close()
    assert all(p.poll() is not None for p in sup.procs)
