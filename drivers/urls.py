"""Device addresses as URLs (deploy/README.md, Configuration).

- Modbus: ``modbus+tcp://host:port/unit`` (port defaults to 502, unit to 1) and
  ``modbus+rtu:///dev/ttyUSB0?baud=19200&unit=1`` (also ``parity``, ``stopbits``).
- Serial line devices: any pyserial URL or device path (``/dev/ttyACM0``,
  ``socket://host:port``, ``rfc2217://...``, ``loop://``).
"""
from __future__ import annotations

from dataclasses import dataclass
from urllib.parse import parse_qs, urlsplit

from drivers.errors import ConfigError


@dataclass(frozen=True)
class ModbusAddress:
    transport: str            # "tcp" or "rtu"
    unit: int
    host: str = ""
    port: int = 502
    device: str = ""          # serial device path for rtu
    baudrate: int = 19200
    parity: str = "N"
    stopbits: int = 1

    def __str__(self) -> str:
        if self.transport == "tcp":
            return f"modbus+tcp://{self.host}:{self.port}/{self.unit}"
        return f"modbus+rtu://{self.device}?baud={self.baudrate}&unit={self.unit}"


def _int(name: str, url: str, what: str, text: str, lo: int, hi: int) -> int:
    try:
        v = int(text)
    except ValueError:
        raise ConfigError(name, f"{what} {text!r} in {url!r} is not an integer") from None
    if not lo <= v <= hi:
        raise ConfigError(name, f"{what} {v} in {url!r} outside [{lo}, {hi}]")
    return v


def parse_modbus_url(url: str, name: str = "light controller") -> ModbusAddress:
    """Parse a ``modbus+tcp://`` or ``modbus+rtu://`` URL; `ConfigError` names what is wrong."""
    if not isinstance(url, str):
        raise ConfigError(name, f"Modbus address {url!r} must be a string URL")
    parts = urlsplit(url)
    query = {k: v[-1] for k, v in parse_qs(parts.query, keep_blank_values=True).items()}
    known = {"tcp": {"unit"}, "rtu": {"unit", "baud", "parity", "stopbits"}}
    if parts.scheme == "modbus+tcp":
        if not parts.hostname:
            raise ConfigError(name, f"{url!r} has no host; expected modbus+tcp://host:port/unit")
        try:
            port = parts.port or 502
        except ValueError:
            raise ConfigError(name, f"port in {url!r} is not a number in [1, 65535]") from None
        path = parts.path.strip("/")
        unit_text = path or query.get("unit", "1")
        bad = set(query) - known["tcp"]
        if bad:
            raise ConfigError(name, f"unknown option(s) {sorted(bad)} in {url!r}; accepted: unit")
        return ModbusAddress("tcp", _int(name, url, "unit id", unit_text, 0, 247), host=parts.hostname, port=port)
    if parts.scheme == "modbus+rtu":
        device = (parts.netloc + parts.path) if parts.netloc else parts.path
        if not device:
            raise ConfigError(name, f"{url!r} has no serial device; expected modbus+rtu:///dev/ttyUSB0?baud=19200&unit=1")
        bad = set(query) - known["rtu"]
        if bad:
            raise ConfigError(name, f"unknown option(s) {sorted(bad)} in {url!r}; accepted: baud, unit, parity, stopbits")
        parity = query.get("parity", "N").upper()
        if parity not in ("N", "E", "O"):
            raise ConfigError(name, f"parity {parity!r} in {url!r}: expected N, E or O")
        return ModbusAddress("rtu", _int(name, url, "unit id", query.get("unit", "1"), 0, 247), device=device,
                             baudrate=_int(name, url, "baud rate", query.get("baud", "19200"), 50, 4_000_000),
                             parity=parity,
                             stopbits=_int(name, url, "stop bits", query.get("stopbits", "1"), 1, 2))
    raise ConfigError(name, f"{url!r}: expected a modbus+tcp://host:port/unit or "
                      f"modbus+rtu:///dev/ttyX?baud=19200&unit=1 URL")
