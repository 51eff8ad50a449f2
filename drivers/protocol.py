"""Wire protocol definitions shared by the drivers and the device emulators.

See ``drivers/PROTOCOL.md`` for the full description. Line protocol (trigger box and
turntable): one ASCII command a line, ``\\n`` terminated (a preceding ``\\r`` is ignored);
every command is answered by exactly one line, ``OK[ <data>]`` or ``ERR <n> <NAME>``;
``FIRE`` is acknowledged with ``OK <seq>`` and later completed by ``DONE <seq>`` (or by
``ABORTED <seq>`` when an ``ABORT`` or the hardware e-stop input cut the sequence short).
``ABORT`` is the one command the host may send while a ``FIRE`` awaits its completion.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

#: Longest accepted command line, terminator excluded.
MAX_LINE = 64
#: Serial settings of both line devices (8N1).
DEFAULT_BAUD = 115200


class LineError(enum.IntEnum):
    """Numbered errors of the line protocol (``ERR <n> <NAME>``)."""

    UNKNOWN_COMMAND = 1
    BAD_ARGUMENT = 2
    OUT_OF_RANGE = 3
    BUSY = 4
    LINE_TOO_LONG = 5
    NO_CHANNELS = 6
    STORAGE = 7
    NOT_HOMED = 8
    FAULT = 9
    ESTOP = 10



ERROR_TEXT = {
    LineError.UNKNOWN_COMMAND: "command not recognised (or not printable ASCII)",
    LineError.BAD_ARGUMENT: "argument missing, extra or not a number",
    LineError.OUT_OF_RANGE: "argument outside the accepted range",
    LineError.BUSY: "a fire sequence or a move is in progress",
    LineError.LINE_TOO_LONG: f"line longer than {MAX_LINE} characters",
    LineError.NO_CHANNELS: "no channel enabled",
    LineError.STORAGE: "settings could not be written to non-volatile memory",
    LineError.NOT_HOMED: "axis not homed",
    LineError.FAULT: "a fault is latched; send CLEAR",
    LineError.ESTOP: "the hardware e-stop input is asserted",
}


def format_error(code: LineError) -> str:
    return f"ERR {int(code)} {code.name}"


@dataclass(frozen=True)
class Reply:
    """One parsed reply line: ``kind`` is ``OK``, ``ERR``, ``DONE`` or ``ABORTED``."""

    kind: str
    data: str = ""
    code: int = 0


def parse_reply(line: bytes) -> Reply | None:
    """Parse one received line (terminator stripped). None when it is not a valid reply."""
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        return None
    text = text.strip("\r")
    if not text.isprintable():
        return None
    if text == "OK":
        return Reply("OK")
    if text.startswith("OK "):
        return Reply("OK", text[3:])
    if text.startswith("DONE "):
        return Reply("DONE", text[5:])
    if text.startswith("ABORTED "):
        return Reply("ABORTED", text[8:])
    if text.startswith("ERR "):
        parts = text.split(" ", 2)
        if len(parts) >= 2 and parts[1].isdigit():
            return Reply("ERR", parts[2] if len(parts) > 2 else "", int(parts[1]))
    return None


def parse_kv(data: str) -> dict[str, str]:
    """``STATE=IDLE MASK=00FF`` -> {'STATE': 'IDLE', 'MASK': '00FF'}."""
    out = {}
    for tok in data.split():
        if "=" in tok:
            k, v = tok.split("=", 1)
            out[k] = v
    return out


# ---------------------------------------------------------------- trigger box
TRIGGER_CHANNELS = 8
TRIGGER_MAX_DELAY_US = 1_000_000
TRIGGER_PULSE_US = (10, 100_000)  # accepted pulse width range
#: The command that cuts a fire sequence short; the only one accepted while a FIRE is pending.
ABORT_COMMAND = "ABORT"

# ---------------------------------------------------------------- turntable
#: Positions travel as integer centidegrees, 0..35999.
TURNTABLE_UNITS_PER_DEG = 100
TURNTABLE_SPEED_DEG_S = (0.1, 3600.0)
TURNTABLE_ACCEL_DEG_S2 = (0.1, 36000.0)


# ---------------------------------------------------------------- light controller (Modbus)
class LightReg(enum.IntEnum):
    """Holding registers of the light controller (protocol addresses, function 3/6/16)."""

    DEVICE_ID = 0        # ro, 0x4C43 ("LC")
    FIRMWARE = 1         # ro, major << 8 | minor
    CHANNELS = 2         # ro, number of channels
    STATUS = 3           # ro, see LightStatus
    OPEN_MASK = 4        # ro, bit n = channel n open circuit
    TEMPERATURE = 5      # ro, 0.1 degC
    COMMAND = 6          # wo, 1 = clear latched faults, 2 = all channels off
    CHANNEL_BASE = 16    # first channel block
    CHANNEL_STRIDE = 4   # registers per channel


class ChannelReg(enum.IntEnum):
    """Offsets inside one channel block (address = 16 + 4 * channel + offset)."""

    ENABLE = 0        # rw, 0 off / 1 on
    INTENSITY = 1     # rw, 0..1000 (per mille)
    STROBE_US = 2     # rw, 0 = continuous, else strobe pulse width in microseconds
    RESERVED = 3


class LightStatus(enum.IntFlag):
    READY = 0x0001
    OVER_TEMPERATURE = 0x0002
    OPEN_CIRCUIT = 0x0004
    FAULT_LATCHED = 0x8000


LIGHT_DEVICE_ID = 0x4C43
LIGHT_MAX_CHANNELS = 8
LIGHT_INTENSITY_MAX = 1000
LIGHT_STROBE_MAX_US = 60_000
LIGHT_REGISTER_COUNT = LightReg.CHANNEL_BASE + LightReg.CHANNEL_STRIDE * LIGHT_MAX_CHANNELS


def channel_address(channel: int, reg: ChannelReg) -> int:
    return int(LightReg.CHANNEL_BASE) + int(LightReg.CHANNEL_STRIDE) * channel + int(reg)


MODBUS_EXCEPTION_TEXT = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "server device failure",
    5: "acknowledge",
    6: "server device busy",
    7: "negative acknowledge",
    8: "memory parity error",
    10: "gateway path unavailable",
    11: "gateway target failed to respond",
}
