"""Fixtures: every backend of each device kind, and emulated rigs with fake scenes."""
from __future__ import annotations

import logging
import socket
import time

import numpy as np
import pytest

from drivers.lights import ModbusLightController
from drivers.triggerbox import SerialTriggerBox
from drivers.turntable import SerialTurntable
from sim.devices.lights import LightModel, ModbusLightServer, SimLightController
from sim.devices.line import PtyLineServer, TcpLineServer
from sim.devices.triggerbox import SimTriggerBox, TriggerBoxModel
from sim.devices.turntable import SimTurntable, TurntableModel

logging.getLogger("pymodbus").setLevel(logging.CRITICAL)

TIMEOUT = 0.6   # reply timeout of the drivers in tests, s (generous: CI machines are shared)


class Backend:
    """A device under test, its model (for inspection and knobs) and its server (or None)."""

    def __init__(self, device, model, server=None):
        self.device, self.model, self.server = device, model, server


@pytest.fixture(params=["sim", "pty", "tcp"])
def trigger_backend(request, tmp_path):
    model = TriggerBoxModel()
    if request.param == "sim":
        yield Backend(SimTriggerBox(model), model)
        return
    srv = PtyLineServer(model, link=tmp_path / "ttyTRIG") if request.param == "pty" else TcpLineServer(model)
    dev = SerialTriggerBox(srv.url, timeout=TIMEOUT)
    yield Backend(dev, model, srv)
    dev.close()
    srv.close()


@pytest.fixture(params=["sim", "pty", "tcp"])
def turntable_backend(request, tmp_path):
    model = TurntableModel(speed_deg_s=1800.0, accel_deg_s2=36000.0)
    if request.param == "sim":
        yield Backend(SimTurntable(model), model)
        return
    srv = PtyLineServer(model, link=tmp_path / "ttyTURN") if request.param == "pty" else TcpLineServer(model)
    dev = SerialTurntable(srv.url, timeout=TIMEOUT)
    yield Backend(dev, model, srv)
    dev.close()
    srv.close()


@pytest.fixture(params=["sim", "tcp", "rtu"])
def lights_backend(request):
    model = LightModel(channels=4)
    if request.param == "sim":
        yield Backend(SimLightController(model), model)
        return
    srv = ModbusLightServer(model, transport=request.param)
    dev = ModbusLightController(srv.url, timeout=TIMEOUT)
    yield Backend(dev, model, srv)
    dev.close()
    srv.close()


class FakeScene:
    """Stands in for sim.render.SimScene: the image encodes what the camera saw.

    Pixel [0, 0] = (camera index, turntable deg / 2, round(100 * mean light level)); the rest
    is noise from ``noise_seed``. ``hooks``: render count -> callable, to misbehave mid-capture.
    """

    def __init__(self, camera_ids, shape=(24, 32)):
        self.ids = list(camera_ids)
        self.shape = shape
        self.renders = 0
        self.hooks: dict = {}
        self.calls: list[tuple] = []

    def render_view(self, camera_id, turntable_deg, light_levels, noise_seed):
        self.calls.append((camera_id, turntable_deg, tuple(light_levels) if light_levels else None, noise_seed))
        rng = np.random.default_rng(noise_seed)
        img = rng.integers(0, 255, (*self.shape, 3), dtype=np.uint8)
        lv = float(np.mean(light_levels)) if light_levels else 1.0
        img[0, 0] = (self.ids.index(camera_id), int(round(turntable_deg / 2)), int(round(100 * lv)))
        self.renders += 1
        hook = self.hooks.pop(self.renders, None)
        if hook:
            hook()
        return img


# ------------------------------------------------- the emulators over a line: raw bytes, drivers
class Wire:
    """Raw bytes to an emulator over TCP: ``ask(b'ID?\\n')`` -> the bytes that come back."""

    def __init__(self, server):
        self.sock = socket.create_connection((server.host, server.port), timeout=1)
        time.sleep(0.02)

    def ask(self, data: bytes, lines: int = 1) -> bytes:
        self.sock.sendall(data)
        out = b""
        while out.count(b"\n") < lines:
            chunk = self.sock.recv(4096)
            assert chunk, "connection closed"
            out += chunk
        return out

    def close(self):
        self.sock.close()


@pytest.fixture
def tb_wire():
    srv = TcpLineServer(TriggerBoxModel())
    w = Wire(srv)
    yield w, srv
    w.close()
    srv.close()


@pytest.fixture
def tt_wire():
    srv = TcpLineServer(TurntableModel(speed_deg_s=3600, accel_deg_s2=36000))
    w = Wire(srv)
    yield w, srv
    w.close()
    srv.close()


@pytest.fixture
def pty_tb(tmp_path):
    srv = PtyLineServer(TriggerBoxModel(), link=tmp_path / "ttyTRIG")
    tb = SerialTriggerBox(srv.url, timeout=0.6)
    yield tb, srv
    tb.close()
    srv.close()
