"""Turntable driver over the line protocol (``drivers/PROTOCOL.md``, turntable)."""
from __future__ import annotations

from drivers.errors import ProtocolError
from drivers.interfaces import Identity, Turntable, TurntablePosition
from drivers.protocol import TURNTABLE_UNITS_PER_DEG as U, Reply
from drivers.line_device import LineDevice
from drivers.serial_line import int_or_fail, kv_or_fail

_STATES = {"IDLE", "MOVING", "HOMING", "FAULT"}


class SerialTurntable(LineDevice, Turntable):
    """A stepper turntable controller on a serial port or pyserial URL."""

    def _do_identity(self) -> Identity:
        def parse(r: Reply) -> Identity:
            kv = kv_or_fail(self.name, r, ("MODEL", "SN", "FW"))
            return Identity(self.kind, kv["MODEL"], kv["SN"], kv["FW"], self.url)
        return self.link.command("ID?", parse)

    def _do_home(self) -> None:
        self.link.command("HOME", self._ok)

    def _do_move(self, deg: float) -> None:
        self.link.command(f"MOVE {round(deg * U) % (360 * U)}", self._ok)

    def _do_position(self) -> TurntablePosition:
        def parse(r: Reply) -> TurntablePosition:
            kv = kv_or_fail(self.name, r, ("STATE", "POS", "INPOS", "HOMED", "FAULT"))
            if kv["STATE"] not in _STATES:
                raise ProtocolError(self.name, f"unknown state {kv['STATE']!r}, expected one of {sorted(_STATES)}")
            pos = int_or_fail(self.name, kv["POS"], "position") / U
            return TurntablePosition(pos, kv["INPOS"] == "1", kv["STATE"], kv["HOMED"] == "1", kv["FAULT"])
        return self.link.command("STATUS?", parse)

    def _do_set_speed(self, v: float) -> None:
        self.link.command(f"SPEED {round(v * U)}", self._ok)

    def _do_set_accel(self, a: float) -> None:
        self.link.command(f"ACCEL {round(a * U)}", self._ok)

    def _do_get_motion(self) -> dict:
        v = self.link.command("SPEED?", lambda r: int_or_fail(self.name, r.data, "speed")) / U
        a = self.link.command("ACCEL?", lambda r: int_or_fail(self.name, r.data, "acceleration")) / U
        return {"speed_deg_s": v, "accel_deg_s2": a}

    def _do_stop(self) -> None:
        self.link.command("STOP", self._ok)

    def _do_abort(self) -> None:
        self.link.interrupt("ABORT", self._ok)

    def _do_clear(self) -> None:
        self.link.command("CLEAR", self._ok)
