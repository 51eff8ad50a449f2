"""Rig.capture() through the real drivers and the emulated devices: the happy path, the
capture folder written, and every fault of the issue (error names the device, nothing
captured is lost, lights end at idle)."""
from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest

from drivers.errors import CaptureError, DeviceDisconnected, DeviceFault, DeviceRefused, DeviceTimeout, CameraTimeout
from drivers.rig import CapturePlan, Rig
from sim.cameras import SimCamera
from sim.devices.rig import EmulatedRig

from tests.drivers.conftest import FakeScene

try:   # the renderer's seed function where it imports (it needs EGL), else the same derivation
    from sim.render import view_noise_seed
except ImportError:  # pragma: no cover
    def view_noise_seed(capture_seed, camera_index, turntable_index):
        ss = np.random.SeedSequence([int(capture_seed) & 0xFFFFFFFF, int(camera_index), int(turntable_index), 0x5E1D])
        return int(ss.generate_state(1, np.uint32)[0])

CAMS = ["c00", "c01", "c02"]
ANGLES = [0.0, 30.0, 60.0]


class Station:
    def __init__(self, line: str, lights: str = "tcp"):
        self.emu = EmulatedRig(line=line, lights=lights, light_channels=4, speed_deg_s=1800, accel_deg_s2=36000)
        self.trigger, self.lights, self.turntable = self.emu.drivers(timeout=0.6)
        self.scene = FakeScene(CAMS)
        self.cameras = [SimCamera(self.scene, cid, i, capture_seed=42, trigger=self.emu.trigger_model,
                                  lights=self.emu.light_model, turntable=self.emu.turntable_model,
                                  noise_seed_fn=view_noise_seed)
                        for i, cid in enumerate(CAMS)]
        self.plan = CapturePlan(angles_deg=list(ANGLES), light_levels=[1.0, 0.8, 0.6, 0.4], settle_s=0.01,
                                image_timeout_s=1.5, fire_timeout_s=2.0, move_timeout_s=4, home_timeout_s=4)
        self.rig = Rig(self.trigger, self.lights, self.turntable, self.cameras, self.plan, idle_after_s=0)

    def close(self):
        self.rig.close()
        self.emu.close()


@pytest.fixture(params=["pty", "tcp"])
def station(request):
    s = Station(request.param)
    yield s
    s.close()


def _saved(out):
    return sorted(p.stem for p in (out / "images").glob("*.png"))


def test_capture_writes_images_and_metadata(station, tmp_path):
    res = station.rig.capture(tmp_path, product="SKU-1", seed=42)
    names = [f"c{c:02d}_t{p:02d}" for p in range(3) for c in range(3)]
    assert [v["name"] for v in res.views] == names and _saved(tmp_path) == sorted(names)
    meta = json.loads((tmp_path / "capture.json").read_text())
    assert meta["status"] == "ok" and meta["product"] == {"id": "SKU-1", "sku": None} and meta["seed"] == 42
    assert [li["level"] for li in meta["light_levels"]] == [1.0, 0.8, 0.6, 0.4]
    assert meta["light_levels"][0] == {"channel": 0, "name": "ch0", "level": 1.0}
    assert meta["turntable_deg"] == ANGLES and meta["started_at"] <= meta["finished_at"]
    assert meta["devices"]["trigger box"]["model"] == "CSTB-8"
    for v in meta["views"]:
        img = cv2.imread(str(tmp_path / v["image"]))[:, :, ::-1]
        c, p = v["camera_index"], v["turntable_index"]
        # what the camera saw at its exposure: its index, the emulated turntable angle, the lights
        assert tuple(img[0, 0]) == (c, int(ANGLES[p] / 2), 70)
        assert v["turntable_deg_measured"] == ANGLES[p] and v["exposure_us"] == 8000
        rest = np.random.default_rng(view_noise_seed(42, c, p)).integers(0, 255, (24, 32, 3), dtype=np.uint8)
        np.testing.assert_array_equal(img.reshape(-1, 3)[1:], rest.reshape(-1, 3)[1:])
    assert station.emu.light_model.levels() == (0.0,) * 4      # idle afterwards
    assert station.emu.trigger_model.fires == 3


def test_every_written_frame_is_handed_on_and_a_failing_consumer_loses_nothing(station, tmp_path):
    handed = {}
    res = station.rig.capture(tmp_path / "a", on_frame=lambda path, rgb: handed.setdefault(path.name, rgb.copy()))
    assert sorted(handed) == sorted(f"{v['name']}.png" for v in res.views)
    for name, rgb in handed.items():  # exactly what the file holds (PNG is lossless)
        np.testing.assert_array_equal(cv2.imread(str(tmp_path / "a" / "images" / name))[:, :, ::-1], rgb)

    calls = []

    def broken(path, rgb):
        calls.append(path.name)
        raise MemoryError("cache full")

    res = station.rig.capture(tmp_path / "b", on_frame=broken)
    meta = json.loads((tmp_path / "b" / "capture.json").read_text())
    assert meta["status"] == "ok" and len(_saved(tmp_path / "b")) == 9 and len(calls) == 1
    assert meta["warnings"] == ["images/c00_t00.png written, but not handed on: cache full"]


def test_sequence_mode_programs_delays(station, tmp_path):
    plan = station.plan
    plan.trigger_mode = "sequence"
    plan.channel_delays_us = {0: 0, 1: 5000, 2: 10000}
    seen = []
    station.emu.trigger_model.add_fire_listener(lambda ch, seq, t: seen.append((ch, t)))
    station.rig.capture(tmp_path, plan=plan)
    assert station.emu.trigger_model.delays[:3] == [0, 5000, 10000]
    first = seen[:3]
    assert [c for c, _ in first] == [0, 1, 2]
    assert 0.0095 <= first[2][1] - first[0][1] < 0.2
    meta = json.loads((tmp_path / "capture.json").read_text())
    assert meta["trigger"]["delays_us"] == {"0": 0, "1": 5000, "2": 10000}


def test_lights_go_idle_after_idle_time(station):
    station.rig.idle_after_s = 0.15
    station.rig.lights_on([0.5, 0.5, 0.5, 0.5])
    assert station.emu.light_model.levels() == (0.5,) * 4
    time.sleep(0.4)
    assert station.emu.light_model.levels() == (0.0,) * 4


def _fails(station, out, device_match: str, cause_type, views_kept: list[str]):
    with pytest.raises(CaptureError) as ei:
        station.rig.capture(out, seed=42)
    err = ei.value
    assert device_match in err.device and device_match in str(err)
    assert isinstance(err.cause, cause_type), repr(err.cause)
    assert err.captured == views_kept and _saved(out) == sorted(views_kept)
    meta = json.loads((out / "capture.json").read_text())
    assert meta["status"] == "failed" and device_match in meta["failed_device"] and device_match in meta["error"]
    assert [v["name"] for v in meta["views"]] == views_kept
    assert station.emu.light_model.levels() == (0.0,) * 4       # lights at idle
    return err


FIRST = ["c00_t00", "c01_t00", "c02_t00"]


def test_fault_trigger_box_silent(station, tmp_path):
    station.scene.hooks[3] = lambda: setattr(station.emu.trigger_server.knobs, "silent", True)
    err = _fails(station, tmp_path, "trigger box", DeviceTimeout, FIRST)
    assert "no reply to" in str(err)


def test_fault_trigger_box_unplugged_then_back(station, tmp_path):
    station.scene.hooks[3] = station.emu.trigger_server.unplug
    _fails(station, tmp_path / "a", "trigger box", (DeviceDisconnected, DeviceTimeout), FIRST)
    station.emu.trigger_server.plug()
    res = station.rig.capture(tmp_path / "b", seed=42)            # same Rig, same drivers
    assert len(res.views) == 9
    assert any("reconnected" in w for w in res.warnings)


def test_fault_modbus_exception(station, tmp_path):
    station.scene.hooks[3] = lambda: setattr(station.emu.light_model, "refuse_next", 4)
    err = _fails(station, tmp_path, "light controller", DeviceRefused, FIRST)
    assert "Modbus exception 4 (server device failure)" in str(err)


def test_fault_modbus_timeout(station, tmp_path):
    station.scene.hooks[3] = lambda: setattr(station.emu.light_model, "drop_next", 1)
    err = _fails(station, tmp_path, "light controller", DeviceTimeout, FIRST)
    assert "no valid answer" in str(err)


def test_fault_light_fault_bit(station, tmp_path):
    station.scene.hooks[3] = lambda: station.emu.light_model.open_channels.add(2)
    err = _fails(station, tmp_path, "light controller", DeviceFault, FIRST)
    assert "open circuit on channel 2" in str(err)


def test_fault_turntable_stall(station, tmp_path):
    station.scene.hooks[6] = lambda: setattr(station.emu.turntable_model, "stall_next_move", True)
    err = _fails(station, tmp_path, "turntable", DeviceFault, FIRST + ["c00_t01", "c01_t01", "c02_t01"])
    assert "STALL" in str(err) and "60.00 deg" in str(err)


def test_fault_one_camera_delivers_nothing(station, tmp_path):
    station.scene.hooks[3] = lambda: setattr(station.cameras[1], "deliver", False)
    err = _fails(station, tmp_path, "simulated camera c01", CameraTimeout, FIRST + ["c00_t01", "c02_t01"])
    assert "no image within 1.5 s of view c01_t01" in str(err)


def test_rtu_lights_capture(tmp_path):
    s = Station("pty", lights="rtu")
    try:
        res = s.rig.capture(tmp_path, seed=1)
        assert len(res.views) == 9 and s.emu.light_model.levels() == (0.0,) * 4
    finally:
        s.close()


def test_capture_with_hot_folder_cameras(tmp_path):
    """Real camera backend in the loop: a tethering stand-in drops one file per camera when
    its trigger channel fires; the rig matches files to views by time and camera id."""
    from drivers.cameras import HotFolderCamera

    emu = EmulatedRig(line="tcp", lights="tcp", speed_deg_s=1800, accel_deg_s2=36000)
    hot = tmp_path / "hot"
    hot.mkdir()
    cams = [HotFolderCamera(hot, cid, trigger_channel=i) for i, cid in enumerate(CAMS)]
    fired = []

    def tether(ch, seq, t):
        img = np.full((8, 8, 3), (ch * 40, seq * 20, 100), np.uint8)
        cv2.imwrite(str(hot / f".{CAMS[ch]}_{seq:04d}.png"), img[:, :, ::-1])
        (hot / f".{CAMS[ch]}_{seq:04d}.png").rename(hot / f"{CAMS[ch]}_{seq:04d}.png")
        fired.append((ch, seq))
    emu.trigger_model.add_fire_listener(tether)
    trig, lights, turn = emu.drivers(timeout=0.6)
    plan = CapturePlan(angles_deg=[0.0, 120.0], settle_s=0.0, image_timeout_s=1.0)
    rig = Rig(trig, lights, turn, cams, plan, idle_after_s=0)
    try:
        res = rig.capture(tmp_path / "cap")
        assert len(res.views) == 6 and len(fired) == 6
        for v in res.views:
            img = cv2.imread(str(tmp_path / "cap" / v["image"]))[:, :, ::-1]
            assert tuple(img[0, 0]) == (v["camera_index"] * 40, v["fire_seq"] * 20, 100)
        assert [v["fire_seq"] for v in res.views] == [1, 1, 1, 2, 2, 2]
    finally:
        rig.close()
        emu.close()


def test_missing_trigger_port_fails_before_anything_moves(tmp_path):
    from drivers.errors import DeviceNotFound
    from drivers.triggerbox import SerialTriggerBox

    s = Station("tcp")
    try:
        s.rig.trigger = SerialTriggerBox(str(tmp_path / "ttyGONE"), timeout=0.2)
        s.emu.light_model.enable[0], s.emu.light_model.intensity[0] = 1, 300     # left on from before
        with pytest.raises(CaptureError, match=r"trigger box .*ttyGONE.*cannot open port") as ei:
            s.rig.capture(tmp_path / "cap")
        assert isinstance(ei.value.cause, DeviceNotFound) and ei.value.captured == []
        meta = json.loads((tmp_path / "cap" / "capture.json").read_text())
        assert meta["status"] == "failed" and "identifying the devices" in meta["error"]
        assert s.emu.light_model.levels() == (0.0,) * 4
        assert s.emu.turntable_model.homed is False
    finally:
        s.close()
