"""The e-stop stops the rig: engaged during a capture on the simulated rig (emulated devices
behind the real drivers), it aborts the capture within 0.5 s, and the trigger box's hardware
e-stop input engages it the same way."""
from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest

from tests.station.conftest import Station, make_settings

BOUND_S = 0.5
ANGLES = [0.0, 120.0, 240.0]


@pytest.fixture
def station(tmp_path, product_mesh, monkeypatch):
    for var in ("STATION_TOKEN", "STATION_HOST", "STATION_DATA_DIR", "STATION_DATABASE_URL"):
        monkeypatch.delenv(var, raising=False)
    settings = make_settings(tmp_path, product_mesh,
                             sim={"preset": "ci", "width": 320, "height": 240, "product": str(product_mesh),
                                  "image_timeout_s": 2.0, "truth": False, "turntable_deg": ANGLES})
    st = Station(settings)
    yield st
    st.close()


def _rig(station):
    from station.rig import backend

    return backend(station.settings)


def _at_position(rig, position: int, then, delay_s: float = 0.15):
    """Call ``then()`` from another thread ``delay_s`` after the rig fired at ``position``
    (while it collects that position's images)."""
    tm = rig.emulated.trigger_model
    started = []

    def on_fire(ch, seq, t):
        if seq == position + 1 and not started:
            started.append(seq)
            threading.Timer(delay_s, then).start()
    tm.add_fire_listener(on_fire)
    return on_fire


def _kept(folder: Path) -> tuple[dict, list[Path]]:
    meta = json.loads((folder / "capture.json").read_text())
    return meta, sorted((folder / "images").glob("*.png"))


def test_estop_during_a_capture_aborts_it_within_bound(station):
    rig = _rig(station)
    tm, tt, lm = rig.emulated.trigger_model, rig.emulated.turntable_model, rig.emulated.light_model
    pulses: list[float] = []
    tm.add_fire_listener(lambda ch, seq, t: pulses.append(time.monotonic()))
    es: dict = {}

    def engage():
        es["wall"], es["mono"] = time.time(), time.monotonic()
        r = station.client.post("/api/v1/rig/estop", json={"reason": "hand in the rig"})
        es["status"] = r.status_code
        while any(lm.levels()) and time.monotonic() - es["mono"] < 2:
            time.sleep(0.002)
        es["lights_off"] = time.monotonic()

    _at_position(rig, 1, engage)
    station.start_worker()
    jid = station.client.post("/api/v1/captures", json={"sku": "SKU-ESTOP"}).json()["id"]
    job = station.wait(jid, timeout=30)
    assert es["status"] == 200
    assert job["state"] == "failed" and job["failed_stage"] == "capture"
    assert "e-stop" in job["error"] and "hand in the rig" in job["error"] and "capture-failed-1/" in job["error"]

    folder = Path(station.store.get(jid).folder)
    assert not (folder / "capture").exists()
    meta, images = _kept(folder / "capture-failed-1")
    assert meta["status"] == "aborted" and "hand in the rig" in meta["error"] and meta["simulated"] is True
    assert sorted(v["image"] for v in meta["views"]) == sorted(f"images/{p.name}" for p in images)
    assert 25 <= len(images) < 50                  # position 0 complete, position 1 cut, no position 2
    assert {v["turntable_index"] for v in meta["views"]} <= {0, 1} and tm.fires == 2

    # e-stop -> last frame written, -> turntable stopped, -> lights off; nothing after it
    last_frame = max(p.stat().st_mtime for p in images)
    assert last_frame - es["wall"] < BOUND_S, last_frame - es["wall"]
    assert tm.aborts and tm.aborts[0] - es["mono"] < BOUND_S
    assert not [t for t in pulses if t > tm.aborts[0]]
    assert tt.aborts and tt.aborts[0][0] - es["mono"] < BOUND_S
    assert es["lights_off"] - es["mono"] < BOUND_S and not any(lm.levels())
    assert not tt.homed                              # the turntable needs homing

    # cleared, the retry homes the turntable and captures the whole product again
    assert station.client.delete("/api/v1/rig/estop").status_code == 200
    station.client.post(f"/api/v1/jobs/{jid}/retry")
    assert station.wait(jid, timeout=30)["state"] == "done"
    meta, images = _kept(folder / "capture")
    assert meta["status"] == "ok" and meta["simulated"] is True and len(images) == 75
    assert (folder / "capture-failed-1" / "capture.json").is_file()       # the aborted one stays


def test_hardware_estop_input_engages_the_station_estop(station):
    from station.worker import HARDWARE_ESTOP_REASON

    rig = _rig(station)
    tm, tt, lm = rig.emulated.trigger_model, rig.emulated.turntable_model, rig.emulated.light_model
    pressed: dict = {}

    def press():
        pressed["mono"] = time.monotonic()
        tm.set_estop_input(True)             # the button wired to the trigger box

    _at_position(rig, 1, press)
    station.start_worker()
    jid = station.client.post("/api/v1/captures", json={"sku": "SKU-HWSTOP"}).json()["id"]
    job = station.wait(jid, timeout=30)
    assert job["state"] == "failed" and "e-stop" in job["error"] and HARDWARE_ESTOP_REASON in job["error"]
    flag = station.client.get("/api/v1/health").json()["estop"]
    assert flag["reason"] == HARDWARE_ESTOP_REASON
    meta, images = _kept(Path(station.store.get(jid).folder) / "capture-failed-1")
    assert meta["status"] == "aborted" and 25 <= len(images) < 50 and tm.fires == 2
    assert tt.aborts[0][0] - pressed["mono"] < BOUND_S and not any(lm.levels())

    # cleared while the button is still pressed: engaged again at once
    station.client.delete("/api/v1/rig/estop")
    t_end = time.monotonic() + 3
    while station.store.flag("estop") is None and time.monotonic() < t_end:
        time.sleep(0.02)
    assert station.store.flag("estop")["reason"] == HARDWARE_ESTOP_REASON
    # released and cleared: it stays cleared
    tm.set_estop_input(False)
    time.sleep(0.2)
    station.client.delete("/api/v1/rig/estop")
    time.sleep(0.3)
    assert station.store.flag("estop") is None


def test_hardware_estop_input_while_idle(station):
    from station.worker import HARDWARE_ESTOP_REASON

    rig = _rig(station)
    station.start_worker()
    rig.lights.set_levels([0.7] * len(rig.rig.lights))
    time.sleep(0.2)
    t0 = time.monotonic()
    rig.emulated.trigger_model.set_estop_input(True)
    rig.emulated.trigger_model.set_estop_input(False)          # a short press, between two polls
    while (station.store.flag("estop") is None or any(rig.emulated.light_model.levels())) \
            and time.monotonic() - t0 < 3:
        time.sleep(0.01)
    assert station.store.flag("estop")["reason"] == HARDWARE_ESTOP_REASON
    assert not any(rig.emulated.light_model.levels()) and time.monotonic() - t0 < 1.0
    r = station.client.post("/api/v1/captures", json={"sku": "SKU-X"})
    assert r.status_code == 409 and "e-stop" in r.json()["detail"]
