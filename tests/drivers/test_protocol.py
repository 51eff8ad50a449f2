"""Protocol tests with recorded bytes: each command's exact request and reply, every error
code, garbage and partial lines, and the drivers' handling of misbehaving links."""
from __future__ import annotations

import threading
import time

import pytest

from drivers.errors import DeviceDisconnected, DeviceNotFound, DeviceRefused, DeviceTimeout, ProtocolError
from drivers.protocol import LineError, parse_reply
from drivers.triggerbox import SerialTriggerBox
from drivers.turntable import SerialTurntable
from drivers.urls import parse_modbus_url
from sim.devices.line import PtyLineServer, TcpLineServer
from sim.devices.triggerbox import TriggerBoxModel




TRIGGER_RECORDED = [
    (b"ID?\n", b"OK MODEL=CSTB-8 SN=TB0001 FW=1.3.0 CH=8\n"),
    (b"MASK?\n", b"OK FF\n"),
    (b"MASK 05\n", b"OK\n"),
    (b"MASK?\n", b"OK 05\n"),
    (b"DELAY 2 1500\n", b"OK\n"),
    (b"DELAY? 2\n", b"OK 1500\n"),
    (b"PULSE 200\n", b"OK\n"),
    (b"PULSE?\n", b"OK 200\n"),
    (b"STATUS?\n", b"OK STATE=IDLE MASK=05 PULSE=200 FIRES=0\n"),
    (b"SAVE\n", b"OK\n"),
    (b"ID?\r\n", b"OK MODEL=CSTB-8 SN=TB0001 FW=1.3.0 CH=8\n"),       # CR LF accepted
    # every error code the trigger box answers
    (b"HELLO\n", b"ERR 1 UNKNOWN_COMMAND\n"),
    (b"\xff\xfe\x01\n", b"ERR 1 UNKNOWN_COMMAND\n"),                   # garbage bytes
    (b"id?\n", b"ERR 1 UNKNOWN_COMMAND\n"),                            # case matters
    (b"DELAY 2\n", b"ERR 2 BAD_ARGUMENT\n"),
    (b"DELAY x 5\n", b"ERR 2 BAD_ARGUMENT\n"),
    (b"MASK 1FF\n", b"ERR 3 OUT_OF_RANGE\n"),
    (b"DELAY 8 0\n", b"ERR 3 OUT_OF_RANGE\n"),
    (b"DELAY 0 1000001\n", b"ERR 3 OUT_OF_RANGE\n"),
    (b"PULSE 5\n", b"ERR 3 OUT_OF_RANGE\n"),
    (b"A" * 65 + b"\n", b"ERR 5 LINE_TOO_LONG\n"),
    (b"MASK 00\n", b"OK\n"),
    (b"FIRE\n", b"ERR 6 NO_CHANNELS\n"),
]


def test_trigger_box_recorded_exchanges(tb_wire):
    w, _ = tb_wire
    for req, rep in TRIGGER_RECORDED:
        assert w.ask(req) == rep, req


def test_trigger_box_fire_ack_then_done_and_busy(tb_wire):
    w, srv = tb_wire
    assert w.ask(b"MASK 03\nDELAY 1 50000\n", lines=2) == b"OK\nOK\n"
    w.sock.sendall(b"FIRE\n")
    time.sleep(0.01)
    w.sock.sendall(b"MASK 01\n")                 # while the sequence runs
    out = w.ask(b"", lines=3)
    assert out == b"OK 1\nERR 4 BUSY\nDONE 1\n"
    assert w.ask(b"STATUS?\n") == b"OK STATE=IDLE MASK=03 PULSE=1000 FIRES=1\n"


def test_trigger_box_storage_error(tb_wire):
    w, srv = tb_wire
    srv.model.storage_fails = True
    assert w.ask(b"SAVE\n") == b"ERR 7 STORAGE\n"


def test_partial_lines_are_assembled(tb_wire):
    w, _ = tb_wire
    w.sock.sendall(b"MA")
    time.sleep(0.05)
    w.sock.sendall(b"SK")
    time.sleep(0.05)
    assert w.ask(b"?\n") == b"OK FF\n"
    assert w.ask(b"\n\nMASK?\n") == b"OK FF\n"     # empty lines ignored


TURNTABLE_RECORDED = [
    (b"ID?\n", b"OK MODEL=CSTT-360 SN=TT0001 FW=2.1.0\n"),
    (b"STATUS?\n", b"OK STATE=IDLE POS=12345 INPOS=1 HOMED=0 FAULT=NONE\n"),
    (b"POS?\n", b"OK 12345\n"),
    (b"MOVE 1500\n", b"ERR 8 NOT_HOMED\n"),
    (b"SPEED 360000\n", b"OK\n"),
    (b"SPEED?\n", b"OK 360000\n"),
    (b"ACCEL 4000000\n", b"ERR 3 OUT_OF_RANGE\n"),
    (b"ACCEL?\n", b"OK 3600000\n"),
    (b"MOVE\n", b"ERR 2 BAD_ARGUMENT\n"),
    (b"SPIN\n", b"ERR 1 UNKNOWN_COMMAND\n"),
]


def test_turntable_recorded_exchanges(tt_wire):
    w, srv = tt_wire
    for req, rep in TURNTABLE_RECORDED:
        assert w.ask(req) == rep, req
    assert w.ask(b"HOME\n") == b"OK\n"
    assert w.ask(b"HOME\n") == b"ERR 4 BUSY\n"
    time.sleep(0.2)
    assert w.ask(b"STATUS?\n") == b"OK STATE=IDLE POS=0 INPOS=1 HOMED=1 FAULT=NONE\n"
    assert w.ask(b"MOVE 36000\n") == b"ERR 3 OUT_OF_RANGE\n"
    srv.model.stall_next_move = True
    assert w.ask(b"MOVE 9000\n") == b"OK\n"
    time.sleep(0.2)
    assert w.ask(b"STATUS?\n") == b"OK STATE=FAULT POS=4500 INPOS=0 HOMED=1 FAULT=STALL\n"
    assert w.ask(b"MOVE 1000\n") == b"ERR 9 FAULT\n"
    assert w.ask(b"CLEAR\n") == b"OK\n"
    assert w.ask(b"STOP\n") == b"OK\n"


def test_parse_reply():
    assert parse_reply(b"OK") == parse_reply(b"OK\r").__class__("OK")
    assert parse_reply(b"ERR 4 BUSY").code == 4
    assert parse_reply(b"DONE 7").data == "7"
    for junk in (b"\xffOK", b"OK\x00", b"ER 1", b"ERR x", b"", b"ok"):
        assert parse_reply(junk) is None


# ------------------------------------------------------------- driver side, over a real pty
def test_driver_sends_exact_bytes(pty_tb):
    tb, srv = pty_tb
    tb.set_enabled([0, 1, 2])
    tb.set_delay(1, 2000)
    tb.fire()
    rx = [d for k, d in srv.traffic if k == "rx"]
    tx = [d for k, d in srv.traffic if k == "tx"]
    assert rx == [b"ID?\n", b"MASK 07\n", b"DELAY 1 2000\n", b"MASK?\n", b"DELAY? 0\n", b"DELAY? 1\n", b"DELAY? 2\n", b"FIRE\n"]
    assert tx == [b"OK MODEL=CSTB-8 SN=TB0001 FW=1.3.0 CH=8\n", b"OK\n", b"OK\n", b"OK 07\n", b"OK 0\n", b"OK 2000\n", b"OK 0\n", b"OK 1\n", b"DONE 1\n"]


def test_driver_skips_garbage_and_assembles_split_replies(pty_tb):
    tb, srv = pty_tb
    srv.knobs.garbage = b"\x00\xff\xfe noise\n"
    assert tb.enabled() == tuple(range(8))
    assert any("garbled" in w for w in tb.warnings)
    srv.knobs.split_replies = True
    assert tb.identity().model == "CSTB-8"


def test_driver_retries_a_dropped_or_corrupted_reply(pty_tb):
    tb, srv = pty_tb
    srv.knobs.drop_replies = 1
    assert tb.delay(3) == 0
    srv.knobs.corrupt_replies = 1
    assert tb.status()["fires"] == 0
    assert sum("retrying" in w for w in tb.warnings) == 2


def test_driver_missing_ack_times_out_naming_device(pty_tb):
    tb, srv = pty_tb
    srv.knobs.silent = True
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match=r"trigger box .*ttyTRIG: no reply to 'MASK\?' within 0.6 s"):
        tb.enabled()
    assert time.monotonic() - t0 < 2.5        # one retry of 0.6 s, no hang
    srv.knobs.silent = False
    assert tb.enabled()                        # recovers


def test_fire_is_never_retried(pty_tb):
    tb, srv = pty_tb
    tb.enabled()
    srv.knobs.drop_replies = 5    # MASK?, DELAY?... retried; make only the FIRE ack vanish
    srv.knobs.drop_replies = 0
    orig = srv.model.handle_line

    def drop_fire_ack(text):
        if text == "FIRE":
            srv.knobs.drop_replies = 1
        return orig(text)
    srv.model.handle_line = drop_fire_ack
    with pytest.raises(DeviceTimeout, match="no reply to 'FIRE'"):
        tb.fire(timeout=0.3)
    assert srv.model.fires == 1               # fired exactly once
    assert [d for k, d in srv.traffic if k == "rx"].count(b"FIRE\n") == 1


def test_one_command_at_a_time(pty_tb):
    tb, srv = pty_tb
    srv.knobs.delay_s = 0.01
    errors = []

    def worker():
        try:
            for _ in range(5):
                tb.status()
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)
    threads = [threading.Thread(target=worker) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    kinds = [k for k, _ in srv.traffic]
    assert kinds == ["rx", "tx"] * 15          # strictly request, reply, request, reply...


@pytest.mark.parametrize("transport", ["pty", "tcp"])
def test_unplug_and_replug_reconnects(transport, tmp_path):
    model = TriggerBoxModel()
    srv = PtyLineServer(model, link=tmp_path / "tty") if transport == "pty" else TcpLineServer(model)
    tb = SerialTriggerBox(srv.url, timeout=0.6)
    try:
        assert tb.identity().serial == "TB0001"
        srv.unplug()
        with pytest.raises((DeviceDisconnected, DeviceTimeout)) as ei:
            tb.status()
        assert "trigger box" in str(ei.value)
        with pytest.raises(DeviceDisconnected, match="cannot reopen"):
            tb.status()                       # still unplugged
        srv.plug()
        assert tb.status()["state"] == "IDLE"  # same driver object, reconnected
        assert tb.link.reconnects == 1
    finally:
        tb.close()
        srv.close()


def test_missing_port_names_it():
    with pytest.raises(DeviceNotFound, match=r"trigger box /dev/ttyNOPE9: cannot open port '/dev/ttyNOPE9'"):
        SerialTriggerBox("/dev/ttyNOPE9").identity()
    with pytest.raises(DeviceNotFound, match="turntable socket://127.0.0.1:1"):
        SerialTurntable("socket://127.0.0.1:1").identity()


def test_refusal_carries_code(pty_tb):
    tb, srv = pty_tb
    srv.model.storage_fails = True
    with pytest.raises(DeviceRefused, match=r"refused 'SAVE': ERR 7 STORAGE") as ei:
        tb.save_settings()
    assert ei.value.code == LineError.STORAGE


def test_malformed_ok_is_protocol_error(pty_tb):
    tb, srv = pty_tb
    orig = srv.model.handle_line
    srv.model.handle_line = lambda text: "OK zz" if text == "MASK?" else orig(text)
    with pytest.raises(ProtocolError, match="mask 'zz' is not a number"):
        tb.enabled()


# ------------------------------------------------------------- URLs
def test_modbus_urls():
    a = parse_modbus_url("modbus+tcp://10.0.0.5:1502/3")
    assert (a.transport, a.host, a.port, a.unit) == ("tcp", "10.0.0.5", 1502, 3)
    assert parse_modbus_url("modbus+tcp://lights/").port == 502
    r = parse_modbus_url("modbus+rtu:///dev/ttyUSB0?baud=19200&unit=1")
    assert (r.transport, r.device, r.baudrate, r.unit, r.parity) == ("rtu", "/dev/ttyUSB0", 19200, 1, "N")
    assert str(r) == "modbus+rtu:///dev/ttyUSB0?baud=19200&unit=1"
    from drivers.errors import ConfigError
    for bad, msg in [("tcp://x:1/1", "expected a modbus"), ("modbus+tcp://h:1/300", r"unit id 300 .* outside \[0, 247\]"),
                     ("modbus+rtu:///dev/x?baud=fast", "baud rate 'fast'"), ("modbus+rtu:///dev/x?speed=1", "unknown option"),
                     ("modbus+rtu://?unit=1", "no serial device"), ("modbus+tcp://h:99999/1", "port")]:
        with pytest.raises(ConfigError, match=msg):
            parse_modbus_url(bad)
