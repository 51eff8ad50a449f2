"""The e-stop at the device level: the ABORT commands of the line protocol (recorded bytes),
the trigger box's hardware e-stop input, and a `Rig` capture aborted on the emulators
(e-stop to last frame and to turntable stop under 0.5 s, nothing after it, what was taken
kept, capture.json ``status: "aborted"``)."""
from __future__ import annotations

import json
import threading
import time

import pytest

from drivers.errors import CaptureAborted, DeviceAborted, DeviceRefused
from drivers.rig import Abort, CapturePlan, Rig
from drivers.turntable import SerialTurntable
from sim.cameras import SimCamera
from sim.devices.line import PtyLineServer
from sim.devices.rig import EmulatedRig
from sim.devices.turntable import TurntableModel

from tests.drivers.conftest import FakeScene

BOUND_S = 0.5      # the e-stop's bound: abort to last frame, abort to turntable stopped


# ------------------------------------------------------------------ recorded bytes
def test_trigger_box_abort_recorded(tb_wire):
    w, srv = tb_wire
    m = srv.model
    pulses = []
    m.add_fire_listener(lambda ch, seq, t: pulses.append(ch))
    assert w.ask(b"ABORT\n") == b"OK\n"                       # idle: accepted, nothing to cut
    assert w.ask(b"ESTOP?\n") == b"OK STATE=0 COUNT=0\n"
    assert w.ask(b"MASK 03\nDELAY 1 300000\n", lines=2) == b"OK\nOK\n"
    w.sock.sendall(b"FIRE\n")
    time.sleep(0.05)                                         # channel 0 pulsed, channel 1 pending
    out = w.ask(b"ABORT\n", lines=3)
    assert out == b"OK 1\nABORTED 1\nOK\n"                    # the cut sequence, then the ABORT's OK
    time.sleep(0.35)
    assert pulses == [0]                                     # channel 1 never pulsed
    assert w.ask(b"STATUS?\n") == b"OK STATE=IDLE MASK=03 PULSE=1000 FIRES=1\n"
    assert w.ask(b"ABORT 1\n") == b"ERR 2 BAD_ARGUMENT\n"


def test_trigger_box_hardware_estop_input_recorded(tb_wire):
    w, srv = tb_wire
    m = srv.model
    assert w.ask(b"MASK 01\nDELAY 0 300000\n", lines=2) == b"OK\nOK\n"
    assert w.ask(b"FIRE\n") == b"OK 1\n"
    m.set_estop_input(True)                                  # the button, mid-sequence
    assert w.ask(b"", lines=1) == b"ABORTED 1\n"              # unsolicited completion
    assert w.ask(b"ESTOP?\n") == b"OK STATE=1 COUNT=1\n"
    assert w.ask(b"FIRE\n") == b"ERR 10 ESTOP\n"               # refused while asserted
    m.set_estop_input(False)
    assert w.ask(b"ESTOP?\n") == b"OK STATE=0 COUNT=1\n"       # the count keeps a short press
    assert w.ask(b"DELAY 0 0\nFIRE\n", lines=3) == b"OK\nOK 2\nDONE 2\n"


def test_turntable_abort_recorded_needs_homing(tt_wire):
    w, srv = tt_wire
    m = srv.model
    assert w.ask(b"HOME\n") == b"OK\n"
    time.sleep(0.2)
    assert w.ask(b"SPEED 9000\nACCEL 90000\n", lines=2) == b"OK\nOK\n"   # 90 deg/s
    assert w.ask(b"MOVE 18000\n") == b"OK\n"
    time.sleep(0.3)
    assert w.ask(b"ABORT\n") == b"OK\n"
    st = w.ask(b"STATUS?\n").decode()
    pos = int(st.split("POS=")[1].split()[0])
    assert 1000 < pos < 5000                                 # stopped in place, on the way
    assert st == f"OK STATE=IDLE POS={pos} INPOS=0 HOMED=0 FAULT=NONE\n"
    time.sleep(0.1)
    assert w.ask(b"POS?\n") == f"OK {pos}\n".encode()          # and stays there
    assert w.ask(b"MOVE 1000\n") == b"ERR 8 NOT_HOMED\n"       # refused until homed again
    assert w.ask(b"ABORT\n") == b"OK\n"                       # idempotent
    assert w.ask(b"SPEED 360000\nACCEL 3600000\nHOME\n", lines=3) == b"OK\nOK\nOK\n"
    time.sleep(0.2)
    assert w.ask(b"STATUS?\n") == b"OK STATE=IDLE POS=0 INPOS=1 HOMED=1 FAULT=NONE\n"
    assert w.ask(b"MOVE 1000\n") == b"OK\n"
    assert len(m.aborts) == 2 and m.aborts[0][2] is True and m.aborts[1][2] is False


# ------------------------------------------------------------------ drivers over a pty
def test_driver_aborts_a_pending_fire_out_of_band(pty_tb):
    tb, srv = pty_tb
    tb.set_enabled([0, 1])
    tb.set_delay(1, 400_000)
    out = {}

    def fire():
        t0 = time.monotonic()
        try:
            tb.fire(timeout=2.0)
        except DeviceAborted as exc:
            out["err"], out["dt"] = exc, time.monotonic() - t0

    th = threading.Thread(target=fire)
    th.start()
    time.sleep(0.1)
    t0 = time.monotonic()
    tb.abort()                       # while the other thread holds the link awaiting DONE
    dt_abort = time.monotonic() - t0
    th.join(2)
    assert "ABORTED 1" in str(out["err"]) and out["dt"] < 0.3 and dt_abort < 0.05
    assert tb.status()["state"] == "IDLE"                    # the line is in step
    tail = srv.traffic[-7:-1]
    assert tail == [("rx", b"FIRE\n"), ("tx", b"OK 1\n"), ("rx", b"ABORT\n"), ("tx", b"ABORTED 1\n"),
                    ("tx", b"OK\n"), ("rx", b"STATUS?\n")]
    assert not any("discarded" in w for w in tb.warnings)


def test_driver_fire_not_sent_after_abort_and_estop_input(pty_tb):
    tb, srv = pty_tb
    ev = threading.Event()
    ev.set()
    with pytest.raises(DeviceAborted, match="not sent"):
        tb.fire(cancel=ev)
    assert (b"FIRE\n") not in [d for k, d in srv.traffic if k == "rx"]
    tb.abort()                                               # idle: an ordinary exchange
    assert srv.traffic[-2:] == [("rx", b"ABORT\n"), ("tx", b"OK\n")]
    assert tb.estop_input() == {"asserted": False, "count": 0}
    srv.model.set_estop_input(True)
    assert tb.estop_input() == {"asserted": True, "count": 1}
    with pytest.raises(DeviceRefused, match="ERR 10 ESTOP"):
        tb.fire()


def test_turntable_driver_abort_mid_move_then_needs_homing(tmp_path):
    model = TurntableModel(speed_deg_s=90.0, accel_deg_s2=900.0)
    srv = PtyLineServer(model, link=tmp_path / "ttyTURN")
    tt = SerialTurntable(srv.url, timeout=0.6)
    try:
        tt.set_speed(3600.0)
        tt.set_accel(36000.0)
        tt.home(timeout=2)
        tt.set_speed(90.0)
        out = {}

        def move():
            try:
                tt.move_to(180.0, timeout=5)
            except DeviceAborted as exc:
                out["err"], out["t"] = exc, time.monotonic()

        th = threading.Thread(target=move)
        th.start()
        time.sleep(0.3)
        t0 = time.monotonic()
        tt.abort()
        th.join(2)
        assert model.aborts[0][0] - t0 < 0.05 and out["t"] - t0 < 0.1
        assert "not homed any more" in str(out["err"])
        p = tt.position()
        assert p.state == "IDLE" and not p.homed and not p.in_position and 5 < p.deg < 40
        assert (b"ABORT\n") in [d for k, d in srv.traffic if k == "rx"]
        with pytest.raises(DeviceRefused, match=r"not homed .*home it before moving .*NOT_HOMED"):
            tt.move_to(10.0)
        tt.set_speed(3600.0)
        tt.home(timeout=2)
        assert tt.move_to(10.0, timeout=2).deg == 10.0
    finally:
        tt.close()
        srv.close()


# ------------------------------------------------------------------ a capture aborted
CAMS = ["c00", "c01", "c02", "c03"]


class SlowScene(FakeScene):
    """Rendering a view takes ``render_s`` (a camera delivering its image)."""

    render_s = 0.03

    def render_view(self, *a, **k):
        time.sleep(self.render_s)
        return super().render_view(*a, **k)


class Bench:
    """A rig on the emulators (real drivers, pty), with a clock on everything that matters."""

    def __init__(self, speed_deg_s: float = 240.0):
        self.emu = EmulatedRig(line="pty", lights="tcp", light_channels=4, speed_deg_s=3600, accel_deg_s2=36000)
        self.trigger, self.lights, self.turntable = self.emu.drivers(timeout=0.6)
        self.scene = SlowScene(CAMS)
        self.cameras = [SimCamera(self.scene, cid, i, capture_seed=1, trigger=self.emu.trigger_model,
                                  lights=self.emu.light_model, turntable=self.emu.turntable_model,
                                  noise_seed_fn=lambda s, c, p: s * 100 + c * 10 + p)
                        for i, cid in enumerate(CAMS)]
        self.plan = CapturePlan(angles_deg=[0.0, 120.0, 240.0], light_levels=[1.0] * 4, settle_s=0.0,
                                image_timeout_s=2.0, move_timeout_s=5, home_timeout_s=5)
        self.rig = Rig(self.trigger, self.lights, self.turntable, self.cameras, self.plan, idle_after_s=0)
        self.speed = speed_deg_s
        self.pulses: list[float] = []      # monotonic, every trigger pulse
        self.frames: list[float] = []      # monotonic, every image written
        self.emu.trigger_model.add_fire_listener(lambda ch, seq, t: self.pulses.append(time.monotonic()))

    def capture(self, out, abort: Abort):
        # slow enough for the turntable to be caught moving (120 deg in 0.5 s)
        self.emu.turntable_model.speed = self.speed
        return self.rig.capture(out, seed=1, abort=abort, on_frame=lambda p, rgb: self.frames.append(time.monotonic()))

    def close(self):
        self.rig.close()
        self.emu.close()


@pytest.fixture
def bench():
    b = Bench()
    yield b
    b.close()


def _estop_when(bench: Bench, cond, reason="e-stop: test") -> dict:
    """Trip the e-stop (rig.abort from another thread, as the station's watch does) once
    ``cond()`` holds; returns its monotonic time."""
    out = {}

    def run():
        while not cond():
            time.sleep(0.002)
        out["t"] = time.monotonic()
        out["errors"] = bench.rig.abort(reason)
    th = threading.Thread(target=run, daemon=True)
    th.start()
    out["thread"] = th
    return out


def _check_aborted(bench: Bench, out, err: CaptureAborted, t_estop: float, reason: str):
    meta = json.loads((out / "capture.json").read_text())
    assert meta["status"] == "aborted" and reason in meta["error"] and meta["aborted"]["reason"] == reason
    saved = sorted(p.stem for p in (out / "images").glob("*.png"))
    assert sorted(v["name"] for v in meta["views"]) == saved == sorted(err.captured)   # what it had, kept
    # e-stop to last frame, and nothing taken after it
    assert max(bench.frames) - t_estop < BOUND_S
    assert not [t for t in bench.pulses if t > bench.emu.trigger_model.aborts[0]]
    assert bench.emu.trigger_model.aborts[0] - t_estop < BOUND_S
    # turntable stopped (ABORT) within the bound and left needing homing
    t_stop, _, _ = bench.emu.turntable_model.aborts[0]
    assert t_stop - t_estop < BOUND_S
    p = bench.turntable.position()
    assert p.state == "IDLE" and not p.homed
    with pytest.raises(DeviceRefused, match="not homed"):
        bench.turntable.move_to(30.0)
    assert bench.emu.light_model.levels() == (0.0,) * 4          # lights off
    return meta


def test_abort_while_collecting_stops_within_bound_and_keeps_what_it_had(bench, tmp_path):
    abort = Abort()
    go = threading.Event()

    def mid_position_1():          # while the 7th view (c02_t01) is being delivered
        go.set()
        time.sleep(0.1)
    bench.scene.hooks[7] = mid_position_1
    es = _estop_when(bench, go.is_set)
    with pytest.raises(CaptureAborted) as ei:
        bench.capture(tmp_path / "cap", abort)
    es["thread"].join(2)
    assert es["errors"] == []
    meta = _check_aborted(bench, tmp_path / "cap", ei.value, es["t"], "e-stop: test")
    # the view being delivered is kept, no further one is collected
    assert len(meta["views"]) == 7 and meta["aborted"]["while"] == "collecting the images of position 1"
    assert meta["aborted"]["not_collected"] == ["c03_t01"]
    assert len(meta["views"]) + len(meta["aborted"]["not_collected"]) == 8
    assert bench.emu.trigger_model.fires == 2                     # position 2 never fired
    assert meta["simulated"] is True
    assert "aborted while collecting" in str(ei.value) and ei.value.reason == "e-stop: test"


def test_abort_while_the_turntable_moves(bench, tmp_path):
    abort = Abort()
    tm = bench.emu.turntable_model
    # the move to 120 deg (0.5 s at 240 deg/s) has started
    es = _estop_when(bench, lambda: len(bench.frames) >= 4 and tm.state() == "MOVING")
    t0 = time.monotonic()
    with pytest.raises(CaptureAborted) as ei:
        bench.capture(tmp_path / "cap", abort)
    es["thread"].join(2)
    meta = _check_aborted(bench, tmp_path / "cap", ei.value, es["t"], "e-stop: test")
    assert meta["aborted"]["while"].startswith("moving the turntable to 120.00")
    t_stop, deg, moving = tm.aborts[0]
    assert moving and 0.0 < deg < 120.0 and t_stop - es["t"] < BOUND_S
    assert len(meta["views"]) == 4 and bench.emu.trigger_model.fires == 1
    assert time.monotonic() - t0 < 2.0
    assert bench.emu.light_model.levels() == (0.0,) * 4


def test_abort_before_the_capture_starts_takes_nothing(bench, tmp_path):
    abort = Abort()
    abort.trip("e-stop: engaged before")
    with pytest.raises(CaptureAborted, match="engaged before"):
        bench.capture(tmp_path / "cap", abort)
    meta = json.loads((tmp_path / "cap" / "capture.json").read_text())
    assert meta["status"] == "aborted" and meta["views"] == [] and bench.emu.trigger_model.fires == 0


def test_hardware_input_cuts_a_capture_short(bench, tmp_path):
    """The button wired to the trigger box, with nobody watching it: the box cuts the fire
    sequence, the rig stops the turntable and the lights and keeps what it had."""
    tb = bench.emu.trigger_model
    bench.plan.trigger_mode = "sequence"
    bench.plan.channel_delays_us = {0: 0, 1: 0, 2: 200_000, 3: 200_000}
    fired = []

    def press(ch, seq, t):
        if seq == 2 and not fired:
            fired.append(time.monotonic())
            tb.set_estop_input(True)
    tb.add_fire_listener(press)
    with pytest.raises(CaptureAborted, match="hardware e-stop input") as ei:
        bench.capture(tmp_path / "cap", Abort())
    meta = json.loads((tmp_path / "cap" / "capture.json").read_text())
    assert meta["status"] == "aborted" and [v["name"] for v in meta["views"]] == ei.value.captured
    assert len(meta["views"]) == 4 and meta["aborted"]["while"] == "firing at position 1"
    assert meta["aborted"]["not_collected"] == [f"c{c:02d}_t01" for c in range(4)]   # the fire was cut
    assert bench.emu.turntable_model.aborts and not bench.emu.turntable_model.homed
    assert bench.emu.light_model.levels() == (0.0,) * 4
    assert not [t for t in bench.pulses if t > fired[0] + 0.01]

