"""Light controller driver over Modbus TCP or RTU (pymodbus sync client).

Register map: ``drivers/PROTOCOL.md`` (light controller) and `drivers.protocol.LightReg`.
Every write is read back and compared. A Modbus exception response becomes `DeviceRefused`
(with its code), no answer `DeviceTimeout`; after a timeout the connection is reopened so
that a late answer cannot be taken for the next one.
"""
from __future__ import annotations

import logging
import threading

from drivers.errors import (DeviceDisconnected, DeviceNotFound, DeviceRefused, DeviceTimeout,
                            ProtocolError)
from drivers.interfaces import Identity, LightController, LightStatusReport
from drivers.protocol import (LIGHT_DEVICE_ID, LIGHT_INTENSITY_MAX, LIGHT_MAX_CHANNELS,
                              MODBUS_EXCEPTION_TEXT, ChannelReg, LightReg, LightStatus,
                              channel_address)
from drivers.urls import parse_modbus_url


def status_report(word: int, open_mask: int, temperature_c: float, channels: int) -> LightStatusReport:
    faults = []
    if word & LightStatus.OVER_TEMPERATURE:
        faults.append(f"over-temperature ({temperature_c:.1f} degC)")
    if word & LightStatus.OPEN_CIRCUIT:
        chans = [c for c in range(channels) if open_mask >> c & 1]
        faults.append("open circuit on channel " + ", ".join(str(c) for c in chans))
    if word & LightStatus.FAULT_LATCHED and not faults:
        faults.append("fault latched (cleared condition; clear_faults() to resume)")
    return LightStatusReport(bool(word & LightStatus.READY), tuple(faults), temperature_c,
                             tuple(c for c in range(channels) if open_mask >> c & 1))


class ModbusLightController(LightController):
    """Light controller at ``modbus+tcp://host:port/unit`` or ``modbus+rtu:///dev/tty?baud=&unit=``."""

    def __init__(self, url: str, timeout: float = 0.5, retries: int = 0, name: str | None = None):
        super().__init__(name or f"light controller {url}")
        self.url = url
        self.address = parse_modbus_url(url, self.name)
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.warnings: list[str] = []
        self._client = None
        self._lock = threading.RLock()
        self._firmware = ""
        logging.getLogger("pymodbus").setLevel(logging.CRITICAL)

    # ---------------------------------------------------------------- transport
    def _make_client(self):
        a = self.address
        if a.transport == "tcp":
            from pymodbus.client import ModbusTcpClient

            return ModbusTcpClient(a.host, port=a.port, timeout=self.timeout, retries=self.retries,
                                   reconnect_delay=0)
        from pymodbus.client import ModbusSerialClient

        return ModbusSerialClient(a.device, baudrate=a.baudrate, parity=a.parity, stopbits=a.stopbits,
                                  timeout=self.timeout, retries=self.retries, reconnect_delay=0)

    def _connected(self):
        if self._client is None:
            import os

            if self.address.transport == "rtu" and not os.path.exists(self.address.device):
                raise DeviceNotFound(self.name, f"serial port {self.address.device!r} does not exist")
            client = self._make_client()
            if not client.connect():
                client.close()
                raise DeviceNotFound(self.name, f"cannot connect to {self.address}")
            self._client = client
        return self._client

    def _reset(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            client.close()

    def _call(self, what: str, fn_name: str, *args, **kw):
        from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

        with self._lock:
            client = self._connected()
            try:
                rr = getattr(client, fn_name)(*args, device_id=self.address.unit, **kw)
            except ModbusIOException as exc:
                self._reset()
                raise DeviceTimeout(self.name, f"no valid answer to {what} within {self.timeout:.3g} s ({exc})") from None
            except ConnectionException as exc:
                self._reset()
                raise DeviceDisconnected(self.name, f"connection lost during {what}: {exc}") from None
            except ModbusException as exc:
                self._reset()
                raise ProtocolError(self.name, f"{what}: {exc}") from None
            if rr.isError():
                code = int(getattr(rr, "exception_code", 0))
                text = MODBUS_EXCEPTION_TEXT.get(code, "unknown exception")
                raise DeviceRefused(self.name, f"refused {what}: Modbus exception {code} ({text})", code)
            return rr

    def read(self, address: int, count: int = 1) -> list[int]:
        rr = self._call(f"read of registers {address}..{address + count - 1}", "read_holding_registers",
                        address, count=count)
        regs = list(rr.registers)
        if len(regs) != count:
            raise ProtocolError(self.name, f"asked for {count} registers at {address}, got {len(regs)}")
        return regs

    def write(self, address: int, values: list[int], verify: bool = True) -> None:
        self._call(f"write of registers {address}..{address + len(values) - 1} = {values}", "write_registers",
                   address, values)
        if verify:
            back = self.read(address, len(values))
            if back != list(values):
                raise ProtocolError(self.name, f"wrote {values} at register {address}, read back {back}")

    def connect(self) -> Identity:
        return self.identity()

    # ---------------------------------------------------------------- hooks
    def _do_identity(self) -> Identity:
        dev_id, fw, channels = self.read(int(LightReg.DEVICE_ID), 3)
        if dev_id != LIGHT_DEVICE_ID:
            raise ProtocolError(self.name, f"device id register holds 0x{dev_id:04X}, expected 0x{LIGHT_DEVICE_ID:04X} "
                                "(is this the light controller?)")
        if not 1 <= channels <= LIGHT_MAX_CHANNELS:
            raise ProtocolError(self.name, f"channel count {channels} outside [1, {LIGHT_MAX_CHANNELS}]")
        self.channels = channels
        self._firmware = f"{fw >> 8}.{fw & 0xFF}"
        return Identity(self.kind, "CSLC-%d" % channels, f"unit {self.address.unit}", self._firmware, str(self.address))

    def _ensure_channels(self) -> None:
        if not self._firmware:
            self._do_identity()

    _ensure_ready = _ensure_channels

    def _do_set_levels(self, levels: list[float]) -> tuple[float, ...]:
        self._ensure_channels()
        if len(levels) != self.channels:
            raise self._bad(f"{len(levels)} light levels given, the controller has {self.channels} channels")
        base = channel_address(0, ChannelReg.ENABLE)
        block = self.read(base, 4 * self.channels)
        for c, v in enumerate(levels):
            i = int(round(v * LIGHT_INTENSITY_MAX))
            block[4 * c + ChannelReg.ENABLE] = 1 if i else 0
            block[4 * c + ChannelReg.INTENSITY] = i
        self.write(base, block)
        return self._do_get_levels()

    def _do_get_levels(self) -> tuple[float, ...]:
        self._ensure_channels()
        block = self.read(channel_address(0, ChannelReg.ENABLE), 4 * self.channels)
        return tuple(block[4 * c + 1] / LIGHT_INTENSITY_MAX if block[4 * c] else 0.0 for c in range(self.channels))

    def _do_set_strobe(self, channel: int, width_us: int) -> None:
        self.write(channel_address(channel, ChannelReg.STROBE_US), [width_us])

    def _do_status(self) -> LightStatusReport:
        self._ensure_channels()
        word, open_mask, temp = self.read(int(LightReg.STATUS), 3)
        return status_report(word, open_mask, temp / 10.0, self.channels)

    def _do_clear_faults(self) -> None:
        self.write(int(LightReg.COMMAND), [1], verify=False)

    def _do_close(self) -> None:
        with self._lock:
            self._reset()
