"""Modbus light controller emulator (register map in ``drivers/PROTOCOL.md``).

`LightModel` is the device: channels with on/off, intensity 0..1000 and strobe width, a
status word with fault bits, firmware version. `ModbusLightServer` serves it with pymodbus
on TCP or on RTU over a pty pair; `SimLightController` is the in-process backend.

Knobs on the model: ``over_temperature`` (status bit; switching a channel on is refused with
exception 4), ``open_channels`` (set of channels with an open circuit; status bit when one of
them is on), ``refuse_next`` (answer the next request with this Modbus exception code),
``delay_s`` (answer late), ``silent`` (never answer), ``drop_next`` (leave the next n requests
unanswered), ``corrupt_next`` (flip a byte of the next response frame).
"""
from __future__ import annotations

import asyncio
import socket
import threading

from pymodbus.constants import ExcCodes
from pymodbus.simulator import DataType, SimData, SimDevice

from drivers.errors import DeviceRefused
from sim.errors import RigError
from drivers.interfaces import Identity, LightController, LightStatusReport
from drivers.lights import status_report
from drivers.protocol import (LIGHT_DEVICE_ID, LIGHT_INTENSITY_MAX, LIGHT_STROBE_MAX_US, MODBUS_EXCEPTION_TEXT,
                              ChannelReg, LightReg, LightStatus, channel_address)
from sim.devices.ptypair import PtyPair

_RO = {LightReg.DEVICE_ID, LightReg.FIRMWARE, LightReg.CHANNELS, LightReg.STATUS,
       LightReg.OPEN_MASK, LightReg.TEMPERATURE}


class ModbusRefusal(Exception):
    def __init__(self, code: int):
        self.code = int(code)
        super().__init__(f"exception {code}")


class LightModel:
    model = "CSLC-4"
    firmware = (2, 4)

    def __init__(self, channels: int = 4, serial: str = "LC0001"):
        self.channels = channels
        self.serial = serial
        self.enable = [0] * channels
        self.intensity = [0] * channels
        self.strobe = [0] * channels
        self.temperature_c = 31.5
        self.over_temperature = False
        self.open_channels: set[int] = set()
        self.latched = 0
        self.refuse_next: int | None = None
        self.delay_s = 0.0
        self.silent = False
        self.corrupt_next = False
        self.requests = 0
        self.drop_next = 0
        self.packets: list[tuple[bool, bytes]] = []
        self.framing = "tcp"
        self._lock = threading.Lock()

    # ---- state
    def levels(self) -> tuple[float, ...]:
        """Current light output per channel, 0..1 (what the simulated cameras see)."""
        with self._lock:
            return tuple(self.intensity[c] / LIGHT_INTENSITY_MAX if self.enable[c] else 0.0
                         for c in range(self.channels))

    def status_word(self) -> int:
        w = 0
        if self.over_temperature:
            w |= LightStatus.OVER_TEMPERATURE
        if self.open_mask():
            w |= LightStatus.OPEN_CIRCUIT
        if w:
            self.latched = 1          # a fault stays latched until COMMAND = 1
        if self.latched:
            w |= LightStatus.FAULT_LATCHED
        else:
            w |= LightStatus.READY
        return int(w)

    def open_mask(self) -> int:
        m = 0
        for c in self.open_channels:
            if 0 <= c < self.channels and self.enable[c] and self.intensity[c] > 0:
                m |= 1 << c
        return m

    def n_registers(self) -> int:
        return int(LightReg.CHANNEL_BASE) + int(LightReg.CHANNEL_STRIDE) * self.channels

    def read(self, address: int) -> int:
        if address == LightReg.DEVICE_ID:
            return LIGHT_DEVICE_ID
        if address == LightReg.FIRMWARE:
            return self.firmware[0] << 8 | self.firmware[1]
        if address == LightReg.CHANNELS:
            return self.channels
        if address == LightReg.STATUS:
            return self.status_word()
        if address == LightReg.OPEN_MASK:
            return self.open_mask()
        if address == LightReg.TEMPERATURE:
            return int(round(self.temperature_c * 10))
        if address == LightReg.COMMAND:
            return 0
        ch, off = divmod(address - int(LightReg.CHANNEL_BASE), int(LightReg.CHANNEL_STRIDE))
        if address >= LightReg.CHANNEL_BASE and ch < self.channels:
            return [self.enable, self.intensity, self.strobe, [0] * self.channels][off][ch]
        raise ModbusRefusal(ExcCodes.ILLEGAL_ADDRESS)

    def _check_address(self, address: int, write: bool) -> None:
        if not 0 <= address < self.n_registers() or LightReg.COMMAND < address < LightReg.CHANNEL_BASE:
            raise ModbusRefusal(ExcCodes.ILLEGAL_ADDRESS)
        if write and address in _RO:
            raise ModbusRefusal(ExcCodes.ILLEGAL_ADDRESS)

    def write_many(self, address: int, values: list[int]) -> None:
        """Validate every value first, then apply all (a refused request changes nothing)."""
        plan = []
        for i, v in enumerate(values):
            a = address + i
            self._check_address(a, True)
            if a == LightReg.COMMAND:
                if v not in (1, 2):
                    raise ModbusRefusal(ExcCodes.ILLEGAL_VALUE)
                plan.append((a, v))
                continue
            ch, off = divmod(a - int(LightReg.CHANNEL_BASE), int(LightReg.CHANNEL_STRIDE))
            limit = {0: 1, 1: LIGHT_INTENSITY_MAX, 2: LIGHT_STROBE_MAX_US, 3: 0}[off]
            if not 0 <= v <= limit:
                raise ModbusRefusal(ExcCodes.ILLEGAL_VALUE)
            if off == ChannelReg.ENABLE and v and self.over_temperature:
                raise ModbusRefusal(ExcCodes.DEVICE_FAILURE)
            plan.append((a, v))
        with self._lock:
            for a, v in plan:
                if a == LightReg.COMMAND:
                    if v == 1 and not (self.over_temperature or self.open_mask()):
                        self.latched = 0
                    if v == 2:
                        self.enable = [0] * self.channels
                    continue
                ch, off = divmod(a - int(LightReg.CHANNEL_BASE), int(LightReg.CHANNEL_STRIDE))
                if off < 3:
                    [self.enable, self.intensity, self.strobe][off][ch] = v

    def read_many(self, address: int, count: int) -> list[int]:
        for a in range(address, address + count):
            self._check_address(a, False)
        return [self.read(a) for a in range(address, address + count)]

    # ---- the pymodbus hook
    async def action(self, function_code, start_address, address, count, registers, set_values):
        self.requests += 1
        if self.silent:
            await asyncio.sleep(3600)
        if self.drop_next > 0:          # no answer to this request
            self.drop_next -= 1
            await asyncio.sleep(5)
            return ExcCodes.DEVICE_BUSY
        if self.delay_s:
            await asyncio.sleep(self.delay_s)
        if self.refuse_next is not None:
            code, self.refuse_next = self.refuse_next, None
            return ExcCodes(code)
        try:
            if set_values is not None:
                self.write_many(address, [int(v) for v in set_values])
            # refresh the register image that pymodbus answers from (and writes into)
            for a in range(address, address + count):
                registers[a - start_address] = self.read(a)
            if set_values is not None:
                for i, v in enumerate(set_values):
                    if address + i == LightReg.COMMAND:
                        set_values[i] = 0
        except ModbusRefusal as exc:
            return ExcCodes(exc.code)
        return None

    def trace_packet(self, sending: bool, data: bytes) -> bytes:
        """pymodbus hook on every frame: records it (``packets``) and applies ``corrupt_next``."""
        if sending and self.corrupt_next and len(data) > 4:
            self.corrupt_next = False
            i = 0 if self.framing == "tcp" else len(data) - 3   # transaction id / data under CRC
            data = data[:i] + bytes([data[i] ^ 0x5A]) + data[i + 1:]
        self.packets.append((sending, bytes(data)))
        del self.packets[:-200]
        return data

    def sim_device(self, unit: int) -> SimDevice:
        return SimDevice(unit, simdata=[SimData(0, count=self.n_registers(), values=0,
                                                datatype=DataType.REGISTERS)],
                         action=self.action)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class ModbusLightServer:
    """Serves a `LightModel` with pymodbus in a background event loop.

    ``transport``: ``"tcp"`` (``url`` = ``modbus+tcp://127.0.0.1:<port>/<unit>``) or ``"rtu"``
    (a pty pair is created: the server on one end, ``url`` names the other).
    """

    def __init__(self, model: LightModel | None = None, transport: str = "tcp", unit: int = 1,
                 host: str = "127.0.0.1", port: int | None = None, baudrate: int = 115200):
        from pymodbus.server import ModbusSerialServer, ModbusTcpServer

        if transport not in ("tcp", "rtu"):
            raise RigError(f"emulated light controller: transport {transport!r}; expected 'tcp' or 'rtu'")
        self.model = model or LightModel()
        self.unit = unit
        self.transport = transport
        self.pair = None
        self.model.framing = transport
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="modbus light server", daemon=True)
        self._thread.start()
        device = self.model.sim_device(unit)
        if transport == "tcp":
            self.port = port or free_tcp_port(host)
            self.url = f"modbus+tcp://{host}:{self.port}/{unit}"

            async def make():
                return ModbusTcpServer(device, address=(host, self.port), trace_packet=self.model.trace_packet)
        else:
            self.pair = PtyPair()
            self.url = f"modbus+rtu://{self.pair.b}?baud={baudrate}&unit={unit}"

            async def make():
                return ModbusSerialServer(device, port=self.pair.a, baudrate=baudrate,
                                          trace_packet=self.model.trace_packet)

        async def start():
            server = await make()
            await server.serve_forever(background=True)
            return server

        self._server = asyncio.run_coroutine_threadsafe(start(), self._loop).result(timeout=10)

    def close(self) -> None:
        if self._server is not None:
            try:
                asyncio.run_coroutine_threadsafe(self._server.shutdown(), self._loop).result(timeout=5)
            except Exception:  # noqa: BLE001 - best effort at teardown
                pass
            self._server = None
        async def cancel_rest():
            for task in asyncio.all_tasks():
                if task is not asyncio.current_task():
                    task.cancel()
        try:
            asyncio.run_coroutine_threadsafe(cancel_rest(), self._loop).result(timeout=5)
        except Exception:  # noqa: BLE001
            pass
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5)
        if self.pair is not None:
            self.pair.close()
            self.pair = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class SimLightController(LightController):
    """In-process `LightController` backend over a `LightModel` (no bytes)."""

    def __init__(self, model: LightModel | None = None, name: str = "simulated light controller"):
        super().__init__(name)
        self.model = model or LightModel()
        self.channels = self.model.channels

    def _call(self, fn, *args):
        try:
            return fn(*args)
        except ModbusRefusal as exc:
            raise DeviceRefused(self.name, f"refused: Modbus exception {exc.code} "
                                f"{MODBUS_EXCEPTION_TEXT.get(exc.code, '')}", exc.code) from None

    def _do_identity(self) -> Identity:
        m = self.model
        return Identity(self.kind, m.model, m.serial, f"{m.firmware[0]}.{m.firmware[1]}", "sim://lights")

    def _do_set_levels(self, levels):
        vals = []
        for c, v in enumerate(levels):
            i = int(round(v * LIGHT_INTENSITY_MAX))
            vals += [1 if i else 0, i, self.model.strobe[c], 0]
        self._call(self.model.write_many, channel_address(0, ChannelReg.ENABLE), vals)
        return self.model.levels()

    def _do_get_levels(self):
        return self.model.levels()

    def _do_set_strobe(self, channel, width_us):
        self._call(self.model.write_many, channel_address(channel, ChannelReg.STROBE_US), [width_us])

    def _do_status(self) -> LightStatusReport:
        m = self.model
        return _status_report(m.status_word(), m.open_mask(), m.temperature_c * 1.0, m.channels)

    def _do_clear_faults(self):
        self._call(self.model.write_many, int(LightReg.COMMAND), [1])


def _status_report(word: int, open_mask: int, temperature_c: float, channels: int) -> LightStatusReport:
    return status_report(word, open_mask, temperature_c, channels)
