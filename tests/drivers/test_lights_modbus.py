"""Light controller over Modbus: golden frames on TCP and RTU, exceptions and silence."""
from __future__ import annotations

import time

import pytest

from drivers.errors import DeviceNotFound, DeviceRefused, DeviceTimeout
from drivers.lights import ModbusLightController
from sim.devices.lights import LightModel, ModbusLightServer


def crc16(data: bytes) -> bytes:
    """Modbus RTU CRC (poly 0xA001), low byte first."""
    crc = 0xFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return bytes([crc & 0xFF, crc >> 8])


@pytest.fixture(params=["tcp", "rtu"])
def served(request):
    srv = ModbusLightServer(LightModel(channels=4), transport=request.param, unit=1)
    lc = ModbusLightController(srv.url, timeout=0.6)
    yield request.param, srv, lc
    lc.close()
    srv.close()


def _frames(srv):
    return [(s, d) for s, d in srv.model.packets]


def test_golden_frames_identity(served):
    transport, srv, lc = served
    lc.identity()
    (s1, req), (s2, rep) = _frames(srv)[-2:]
    assert (s1, s2) == (False, True)
    pdu_req = bytes.fromhex("01 03 0000 0003")          # unit 1, read holding 0..2
    pdu_rep = bytes.fromhex("01 03 06 4C43 0204 0004")  # id 'LC', fw 2.4, 4 channels
    if transport == "tcp":
        tid = req[:2]
        assert req == tid + bytes.fromhex("0000 0006") + pdu_req
        assert rep == tid + bytes.fromhex("0000 0009") + pdu_rep
    else:
        assert req == pdu_req + crc16(pdu_req) == bytes.fromhex("01 03 0000 0003 05CB")
        assert rep == pdu_rep + crc16(pdu_rep)


def test_golden_frames_write_channel_block(served):
    transport, srv, lc = served
    lc.identity()
    lc.set_levels([0.5, 0, 0, 1])
    frames = [d for s, d in _frames(srv) if not s]
    write = next(d for d in frames if (d[7] if transport == "tcp" else d[1]) == 0x10)
    body = write[6:] if transport == "tcp" else write[:-2]
    # unit 1, write multiple, start 16, 16 registers, 32 bytes: [on, intensity, strobe, 0] x 4
    assert body == bytes.fromhex("01 10 0010 0010 20 0001 01F4 0000 0000 0000 0000 0000 0000 "
                                 "0000 0000 0000 0000 0001 03E8 0000 0000")


def test_every_exception_code_is_named(served):
    _, srv, lc = served
    lc.identity()
    for code, text in [(1, "illegal function"), (2, "illegal data address"), (3, "illegal data value"),
                       (4, "server device failure"), (6, "server device busy")]:
        srv.model.refuse_next = code
        with pytest.raises(DeviceRefused, match=rf"light controller modbus\+.*refused read of registers 3..5: "
                                                rf"Modbus exception {code} \({text}\)") as ei:
            lc.status()
        assert ei.value.code == code
    # real refusals from the register map
    with pytest.raises(DeviceRefused, match="exception 2"):
        lc.write(0, [1])                                      # read-only register
    with pytest.raises(DeviceRefused, match="exception 2"):
        lc.read(8, 1)                                         # hole in the map
    with pytest.raises(DeviceRefused, match="exception 3"):
        lc.write(17, [1001])                                  # intensity above 1000
    assert srv.model.intensity[0] == 0                        # refused request changed nothing


def test_silence_times_out_then_recovers(served):
    _, srv, lc = served
    lc.identity()
    srv.model.drop_next = 1
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match="light controller .*no valid answer to read of registers 3..5 within 0.6 s"):
        lc.status()
    assert time.monotonic() - t0 < 2.0                      # one try of 0.6 s, no hang
    assert lc.status().ready                                  # reconnected, next request answered


def test_corrupted_frame_is_not_accepted(served):
    _, srv, lc = served
    lc.identity()
    srv.model.corrupt_next = True
    with pytest.raises((DeviceTimeout, DeviceRefused)):
        lc.status()
    assert lc.status().ready


def test_missing_endpoints_name_the_device():
    with pytest.raises(DeviceNotFound, match=r"serial port '/dev/ttyNOPE3' does not exist"):
        ModbusLightController("modbus+rtu:///dev/ttyNOPE3?baud=19200&unit=1").identity()
    with pytest.raises(DeviceNotFound, match=r"cannot connect to modbus\+tcp://127.0.0.1:1/1"):
        ModbusLightController("modbus+tcp://127.0.0.1:1/1", timeout=0.2).identity()
