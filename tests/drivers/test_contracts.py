"""One contract test class per device interface, run against every backend."""
from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from drivers.cameras import HotFolderCamera, OpenCVCamera
from drivers.errors import CameraTimeout, ConfigError, DeviceAborted, DeviceFault, DeviceRefused
from drivers.interfaces import Shot
from drivers.protocol import LineError
from sim.cameras import SimCamera
from sim.devices.triggerbox import SimTriggerBox, TriggerBoxModel

from tests.drivers.conftest import FakeScene


class TestTriggerBoxContract:
    def test_identity(self, trigger_backend):
        ident = trigger_backend.device.identity()
        assert (ident.kind, ident.model, ident.serial, ident.firmware) == ("trigger box", "CSTB-8", "TB0001", "1.3.0")
        assert trigger_backend.device.channels == 8

    def test_mask_delay_pulse_roundtrip(self, trigger_backend):
        tb, m = trigger_backend.device, trigger_backend.model
        tb.set_enabled([0, 2, 7])
        assert tb.enabled() == (0, 2, 7)
        assert m.mask == 0b10000101
        tb.set_delay(2, 1500)
        assert tb.delay(2) == 1500 and m.delays[2] == 1500
        tb.set_pulse(500)
        assert tb.status()["pulse_us"] == 500

    def test_input_validation_names_range(self, trigger_backend):
        tb = trigger_backend.device
        with pytest.raises(ConfigError, match=r"channel 8 does not exist, channels are 0..7"):
            tb.set_enabled([8])
        with pytest.raises(ConfigError, match=r"outside \[0, 1000000\] us"):
            tb.set_delay(0, 2_000_000)
        with pytest.raises(ConfigError, match=r"pulse width 5 us outside"):
            tb.set_pulse(5)
        assert trigger_backend.model.mask == 0xFF   # nothing reached the device

    def test_fire_waits_for_completion_in_delay_order(self, trigger_backend):
        tb, m = trigger_backend.device, trigger_backend.model
        seen = []
        m.add_fire_listener(lambda ch, seq, t: seen.append((ch, seq, t)))
        tb.set_enabled([0, 1, 3])
        tb.set_delay(0, 20_000)
        tb.set_delay(1, 0)
        tb.set_delay(3, 10_000)
        rep = tb.fire(timeout=1.0)
        assert rep.seq == 1 and rep.channels == (0, 1, 3) and rep.delays_us == (20_000, 0, 10_000)
        assert [c for c, _, _ in seen] == [1, 3, 0]          # completed before fire() returned
        assert 0.019 <= seen[-1][2] - seen[0][2] < 0.2       # late under load, never early
        assert rep.t_done - rep.t_fire >= 0.020
        assert tb.status() == {"state": "IDLE", "mask": 0b1011, "pulse_us": 1000, "fires": 1}

    def test_fire_without_channels_is_refused(self, trigger_backend):
        tb = trigger_backend.device
        tb.set_enabled([])
        with pytest.raises(DeviceRefused, match="NO_CHANNELS") as ei:
            tb.fire()
        assert ei.value.code == LineError.NO_CHANNELS

    def test_save_settings(self, trigger_backend):
        tb, m = trigger_backend.device, trigger_backend.model
        tb.set_delay(4, 77)
        tb.save_settings()
        assert m.saved["delays"][4] == 77
        m.storage_fails = True
        with pytest.raises(DeviceRefused, match="STORAGE"):
            tb.save_settings()

    def test_abort_cuts_a_fire_short(self, trigger_backend):
        tb, m = trigger_backend.device, trigger_backend.model
        seen = []
        m.add_fire_listener(lambda ch, seq, t: seen.append(ch))
        tb.set_enabled([0, 1])
        tb.set_delay(1, 300_000)
        threading.Timer(0.05, tb.abort).start()      # from another thread, while fire() waits
        t0 = time.monotonic()
        with pytest.raises(DeviceAborted, match="cut short"):
            tb.fire(timeout=2.0)
        assert time.monotonic() - t0 < 0.25
        time.sleep(0.3)
        assert seen == [0] and tb.status()["state"] == "IDLE"    # channel 1 never pulsed
        tb.abort()                                              # idle: harmless
        tb.set_delay(1, 0)
        assert tb.fire(timeout=1.0).seq == 2 and seen == [0, 0, 1]

    def test_fire_not_sent_once_cancelled(self, trigger_backend):
        ev = threading.Event()
        ev.set()
        with pytest.raises(DeviceAborted, match="not sent"):
            trigger_backend.device.fire(cancel=ev)
        assert trigger_backend.model.fires == 0

    def test_hardware_estop_input(self, trigger_backend):
        tb, m = trigger_backend.device, trigger_backend.model
        assert tb.estop_input() == {"asserted": False, "count": 0}
        m.set_estop_input(True)
        assert tb.estop_input() == {"asserted": True, "count": 1} and tb.state()["estop_input"] is True
        with pytest.raises(DeviceRefused, match="ESTOP") as ei:
            tb.fire()
        assert ei.value.code == LineError.ESTOP
        m.set_estop_input(False)
        assert tb.estop_input() == {"asserted": False, "count": 1}
        assert tb.fire(timeout=1.0).seq == 1


class TestTurntableContract:
    def test_identity_and_state(self, turntable_backend):
        tt = turntable_backend.device
        assert tt.identity().model == "CSTT-360"
        st = tt.state()
        assert st["homed"] is False and st["deg"] == pytest.approx(123.45)

    def test_move_before_home_refused(self, turntable_backend):
        with pytest.raises(DeviceRefused, match="NOT_HOMED"):
            turntable_backend.device.move_to(10)

    def test_home_and_moves(self, turntable_backend):
        tt = turntable_backend.device
        p = tt.home(timeout=2)
        assert p.homed and p.deg == 0.0 and p.in_position
        for a in (15.0, 30.0, 359.99, 0.0):
            p = tt.move_to(a, timeout=2)
            assert p.deg == pytest.approx(a, abs=1e-9) and p.in_position and p.state == "IDLE"
        assert tt.move_to(-90, timeout=2).deg == 270.0      # wrapped

    def test_moving_state_and_speed(self, turntable_backend):
        tt = turntable_backend.device
        tt.home(timeout=2)
        tt.set_speed(180.0)
        tt.set_accel(1800.0)
        assert tt.motion() == {"speed_deg_s": 180.0, "accel_deg_s2": 1800.0}
        t0 = time.monotonic()
        tt.move_to(90.0, wait=False)
        mid = tt.position()
        assert mid.state == "MOVING" and not mid.in_position
        tt.wait_in_position(3)
        # 90 deg at 180 deg/s, 1800 deg/s^2: 0.5 s + 0.1 s
        assert 0.55 <= time.monotonic() - t0 < 1.5

    def test_stall_fault_and_clear(self, turntable_backend):
        tt, m = turntable_backend.device, turntable_backend.model
        tt.home(timeout=2)
        m.stall_next_move = True
        with pytest.raises(DeviceFault, match=r"STALL fault at 50.00 deg \(target 100.00 deg\)") as ei:
            tt.move_to(100, timeout=2)
        assert ei.value.faults == ("STALL",)
        with pytest.raises(DeviceRefused, match="FAULT"):
            tt.move_to(10)
        tt.clear_fault()
        assert tt.move_to(10, timeout=2).deg == 10.0

    def test_limit_fault(self, turntable_backend):
        tt, m = turntable_backend.device, turntable_backend.model
        tt.home(timeout=2)
        m.limit_deg = 200.0
        with pytest.raises(DeviceFault, match="LIMIT fault at 200.00 deg"):
            tt.move_to(250, timeout=2)

    def test_abort_stops_in_place_and_needs_homing(self, turntable_backend):
        tt, m = turntable_backend.device, turntable_backend.model
        tt.home(timeout=2)
        tt.set_speed(180.0)
        tt.set_accel(1800.0)
        tt.move_to(90.0, wait=False)
        time.sleep(0.2)
        tt.abort()
        p = tt.position()
        assert p.state == "IDLE" and not p.homed and not p.in_position and 5 < p.deg < 60
        time.sleep(0.05)
        assert tt.position().deg == p.deg                      # stopped in place
        assert m.aborts[-1][2] is True
        with pytest.raises(DeviceRefused, match="not homed") as ei:
            tt.move_to(10)
        assert ei.value.code == LineError.NOT_HOMED
        with pytest.raises(DeviceAborted, match="not homed any more"):
            tt.wait_in_position(1)
        tt.set_speed(1800.0)
        tt.set_accel(36000.0)
        assert tt.home(timeout=2).homed
        assert tt.move_to(10, timeout=2).deg == 10.0

    def test_abort_wakes_a_waiting_move(self, turntable_backend):
        tt = turntable_backend.device
        tt.home(timeout=2)
        tt.set_speed(90.0)
        threading.Timer(0.1, tt.abort).start()
        t0 = time.monotonic()
        with pytest.raises(DeviceAborted):
            tt.move_to(180.0, timeout=5)
        assert time.monotonic() - t0 < 0.4

    def test_validation(self, turntable_backend):
        tt = turntable_backend.device
        with pytest.raises(ConfigError, match="finite"):
            tt.move_to(float("nan"))
        with pytest.raises(ConfigError, match=r"speed 0 deg/s outside \[0.1, 3600.0\]"):
            tt.set_speed(0)


class TestLightControllerContract:
    def test_identity(self, lights_backend):
        ident = lights_backend.device.identity()
        assert ident.firmware == "2.4" and lights_backend.device.channels == 4

    def test_levels_read_back(self, lights_backend):
        lc, m = lights_backend.device, lights_backend.model
        out = lc.set_levels([0.5, 1.0, 0.0, 0.2504])
        assert out == (0.5, 1.0, 0.0, 0.25)
        assert m.levels() == out and m.enable == [1, 1, 0, 1] and m.intensity == [500, 1000, 0, 250]
        assert lc.levels() == out
        lc.idle()
        assert m.levels() == (0.0,) * 4

    def test_strobe(self, lights_backend):
        lights_backend.device.set_strobe(2, 800)
        assert lights_backend.model.strobe[2] == 800
        with pytest.raises(ConfigError, match=r"strobe width 70000 us outside \[0, 60000\]"):
            lights_backend.device.set_strobe(2, 70000)

    def test_validation(self, lights_backend):
        lc = lights_backend.device
        lc.identity()
        with pytest.raises(ConfigError, match="3 light levels given, the controller has 4 channels"):
            lc.set_levels([0.1, 0.2, 0.3])
        with pytest.raises(ConfigError, match=r"level 1.5 for channel 1 outside \[0, 1\]"):
            lc.set_levels([0.1, 1.5, 0.3, 0])

    def test_fault_bits(self, lights_backend):
        lc, m = lights_backend.device, lights_backend.model
        assert lc.check().ready
        lc.set_levels([0, 0.3, 0, 0])
        m.open_channels = {1}
        with pytest.raises(DeviceFault, match="open circuit on channel 1") as ei:
            lc.check()
        assert ei.value.faults == ("open circuit on channel 1",)
        m.open_channels = set()
        m.over_temperature = True
        m.temperature_c = 85.0
        st = lc.status()
        assert not st.ready and st.faults[0] == "over-temperature (85.0 degC)"
        # switching a channel on while over temperature: exception 4
        with pytest.raises(DeviceRefused) as ei:
            lc.set_levels([1, 0, 0, 0])
        assert ei.value.code == 4
        m.over_temperature = False
        st = lc.status()
        assert st.ready is False and st.faults == ("fault latched (cleared condition; clear_faults() to resume)",)
        lc.clear_faults()
        assert lc.status().ready and lc.status().faults == ()


def _cam_backends():
    return ["hotfolder", "opencv", "sim"]


@pytest.fixture(params=_cam_backends())
def camera_backend(request, tmp_path):
    """(camera, deliver(shot) -> expected RGB image or None, cleanup)."""
    rng = np.random.default_rng(7)
    if request.param == "hotfolder":
        folder = tmp_path / "hot"
        folder.mkdir()
        cam = HotFolderCamera(folder, "c01", clock_skew_s=0.2)

        def deliver(shot):
            img = rng.integers(0, 255, (20, 30, 3), dtype=np.uint8)
            cv2.imwrite(str(folder / f"tmp_{shot.view}.png"), img[:, :, ::-1])
            (folder / f"tmp_{shot.view}.png").rename(folder / f"c01_{shot.view}.png")
            return img
        yield cam, deliver
    elif request.param == "opencv":
        frames = []
        for i in range(4):
            img = rng.integers(0, 255, (20, 30, 3), dtype=np.uint8)
            cv2.imwrite(str(tmp_path / f"frame_{i:03d}.png"), img[:, :, ::-1])
            frames.append(img)
        cam = OpenCVCamera(str(tmp_path / "frame_%03d.png"), "c01")
        it = iter(frames)
        yield cam, (lambda shot: next(it))
        cam.close()
    else:
        model = TriggerBoxModel()
        tb = SimTriggerBox(model)
        scene = FakeScene(["c00", "c01"])
        def seed_fn(s, c, p):
            return s * 1000 + c * 100 + p
        cam = SimCamera(scene, "c01", 1, capture_seed=5, trigger=model, noise_seed_fn=seed_fn)

        def deliver(shot):
            tb.fire(timeout=1)
            return scene.render_view("c01", shot.turntable_deg, None, seed_fn(5, 1, shot.turntable_index))
        yield cam, deliver
        cam.close()


class TestCameraContract:
    def test_identity(self, camera_backend):
        cam, _ = camera_backend
        assert cam.identity().kind == "camera" and cam.camera_id == "c01"

    def test_collect_delivers_the_shot(self, camera_backend):
        cam, deliver = camera_backend
        for p in range(2):
            shot = Shot(f"c01_t{p:02d}", 1, p, 15.0 * p)
            cam.arm(shot)
            expected = deliver(shot)
            frame = cam.collect(timeout=2)
            assert frame.image.dtype == np.uint8 and frame.image.shape == expected.shape
            np.testing.assert_array_equal(frame.image, expected)

    def test_collect_before_arm(self, camera_backend):
        cam, _ = camera_backend
        with pytest.raises(ConfigError, match="collect\\(\\) called before arm\\(\\)"):
            cam.collect()


def test_hotfolder_times_out_naming_camera_and_ignores_old_and_foreign_files(tmp_path):
    cam = HotFolderCamera(tmp_path, "c02", clock_skew_s=0.0)
    img = np.zeros((4, 4, 3), np.uint8)
    cv2.imwrite(str(tmp_path / "c02_old.png"), img)           # there before arming
    cam.arm(Shot("c02_t00", 2, 0, 0.0))
    cv2.imwrite(str(tmp_path / "c03_new.png"), img)           # another camera's file
    t0 = time.monotonic()
    with pytest.raises(CameraTimeout, match=r"camera c02: no image matching 'c02_\*' arrived .* within 0.15 s"):
        cam.collect(timeout=0.15)
    assert time.monotonic() - t0 < 0.5


def test_hotfolder_waits_for_file_being_written(tmp_path):
    cam = HotFolderCamera(tmp_path, "c00", poll_s=0.02)
    img = np.full((10, 10, 3), 200, np.uint8)
    ok, png = cv2.imencode(".png", img)
    cam.arm(Shot("c00_t00", 0, 0, 0.0))

    def slow_write():
        with open(tmp_path / "c00_0001.png", "wb") as f:
            f.write(png.tobytes()[:20])
            f.flush()
            time.sleep(0.1)
            f.write(png.tobytes()[20:])
    th = threading.Thread(target=slow_write)
    th.start()
    frame = cam.collect(timeout=2)
    th.join()
    assert (frame.image == 200).all()


def test_opencv_missing_source_names_camera(tmp_path):
    from drivers.errors import DeviceNotFound
    cam = OpenCVCamera(str(tmp_path / "nope.avi"), "c04")
    with pytest.raises(DeviceNotFound, match="camera c04: video source .*nope.avi' does not exist"):
        cam.identity()


def test_channel_counts_come_from_the_device():
    """Validation uses the channel count the device reports, even before identity()."""
    from drivers.lights import ModbusLightController
    from drivers.triggerbox import SerialTriggerBox
    from sim.devices.lights import LightModel, ModbusLightServer
    from sim.devices.line import TcpLineServer

    with ModbusLightServer(LightModel(channels=6)) as srv:
        lc = ModbusLightController(srv.url, timeout=0.6)
        assert lc.set_levels([0.1] * 6) == (0.1,) * 6
        with pytest.raises(ConfigError, match="4 light levels given, the controller has 6 channels"):
            lc.set_levels([0.1] * 4)
        lc.close()
    srv = TcpLineServer(TriggerBoxModel(channels=4))
    try:
        tb = SerialTriggerBox(srv.url, timeout=0.6)
        with pytest.raises(ConfigError, match="channel 5 does not exist, channels are 0..3"):
            tb.set_enabled([5])
        tb.close()
    finally:
        srv.close()
