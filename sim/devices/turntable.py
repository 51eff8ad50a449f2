"""Turntable emulator: a stepper rotary stage with trapezoidal moves, homing and faults.

Same line conventions as the trigger box (``drivers/PROTOCOL.md``, turntable). Positions
travel in centidegrees. Knobs: ``stall_next_move`` (the next move stops half-way with a
STALL fault), ``limit_deg`` (a limit switch: a move across it stops there with LIMIT).

``ABORT`` (the e-stop) stops the axis in place at once, from any state, and leaves it
un-homed: ``MOVE`` answers ``ERR 8 NOT_HOMED`` and ``STATUS?`` reports ``INPOS=0 HOMED=0``
until ``HOME`` has completed. ``aborts`` records ``(monotonic time, position deg, was
moving)`` of every abort.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Callable

from drivers.errors import DeviceRefused
from drivers.interfaces import Identity, Turntable, TurntablePosition
from drivers.protocol import (TURNTABLE_ACCEL_DEG_S2, TURNTABLE_SPEED_DEG_S,
                              TURNTABLE_UNITS_PER_DEG as U, LineError, format_error)
from sim.devices.line import LineCommandError
from sim.devices.line_model import LineDeviceModel, int_arg


def _travel(d: float, v: float, a: float) -> tuple[float, Callable[[float], float]]:
    """Trapezoidal profile over distance d >= 0: (duration, s(t))."""
    if d <= 0:
        return 0.0, lambda t: 0.0
    if d >= v * v / a:          # reaches cruise speed
        ta = v / a
        T = d / v + ta

        def s(t: float) -> float:
            if t < ta:
                return 0.5 * a * t * t
            if t < T - ta:
                return 0.5 * a * ta * ta + v * (t - ta)
            r = max(T - t, 0.0)
            return d - 0.5 * a * r * r
        return T, s
    ta = math.sqrt(d / a)

    def s2(t: float) -> float:
        if t < ta:
            return 0.5 * a * t * t
        r = max(2 * ta - t, 0.0)
        return d - 0.5 * a * r * r
    return 2 * ta, s2


class TurntableModel(LineDeviceModel):
    model = "CSTT-360"
    firmware = "2.1.0"

    def __init__(self, serial: str = "TT0001", speed_deg_s: float = 90.0, accel_deg_s2: float = 360.0,
                 start_deg: float = 123.45):
        self.serial = serial
        self.speed = speed_deg_s
        self.accel = accel_deg_s2
        self.homed = False
        self.fault = "NONE"
        self.stall_next_move = False
        self.limit_deg: float | None = None
        self._lock = threading.Lock()
        self._pos = start_deg            # position when the current move started (or at rest)
        self._move: tuple | None = None  # (t0, start, signed distance, T, s, kind, stop_at)
        self.aborted = False             # stopped by ABORT, needs homing (INPOS=0)
        self.aborts: list[tuple[float, float, bool]] = []
        self._sink = None

    # ---- kinematics
    def _update(self) -> None:
        if self._move is None:
            return
        t0, start, dist, T, s, kind, stop_at = self._move
        t = time.monotonic() - t0
        sign = 1.0 if dist >= 0 else -1.0
        if stop_at is not None and s(min(t, T)) >= stop_at[0]:
            self._pos = (start + sign * stop_at[0]) % 360.0
            self._move = None
            self.fault = stop_at[1]
            return
        if t >= T:
            self._pos = (start + dist) % 360.0
            self._move = None
            if kind == "HOMING":
                self.homed = True
                self._pos = 0.0
            return

    def _pos_now(self) -> float:
        if self._move is None:
            return self._pos
        t0, start, dist, T, s, _, _ = self._move
        t = min(time.monotonic() - t0, T)
        return (start + (1.0 if dist >= 0 else -1.0) * s(t)) % 360.0

    def state(self) -> str:
        with self._lock:
            self._update()
            if self.fault != "NONE":
                return "FAULT"
            if self._move is not None:
                return self._move[5]
            return "IDLE"

    def position_deg(self) -> float:
        with self._lock:
            self._update()
            return round(self._pos_now() * U) / U % 360.0

    def _start(self, target: float, kind: str) -> None:
        start = self._pos_now()
        dist = target - start        # absolute axis: no wrap through 0
        T, s = _travel(abs(dist), self.speed, self.accel)
        stop_at = None
        if kind == "MOVING" and self.stall_next_move and abs(dist) > 0:
            self.stall_next_move = False
            stop_at = (abs(dist) / 2, "STALL")
        elif kind == "MOVING" and self.limit_deg is not None and min(start, target) < self.limit_deg < max(start, target):
            stop_at = (abs(self.limit_deg - start), "LIMIT")
        self._pos = start
        self._move = (time.monotonic(), start, dist, T, s, kind, stop_at)

    # ---- API (raises LineCommandError)
    def home(self) -> None:
        with self._lock:
            self._update()
            if self.fault != "NONE":
                raise LineCommandError(LineError.FAULT)
            if self._move is not None:
                raise LineCommandError(LineError.BUSY)
            self.aborted = False
            self._start(0.0, "HOMING")

    def move(self, deg: float) -> None:
        with self._lock:
            self._update()
            if not 0 <= deg < 360:
                raise LineCommandError(LineError.OUT_OF_RANGE)
            if self.fault != "NONE":
                raise LineCommandError(LineError.FAULT)
            if not self.homed:
                raise LineCommandError(LineError.NOT_HOMED)
            if self._move is not None:
                raise LineCommandError(LineError.BUSY)
            self._start(deg, "MOVING")

    def stop(self) -> None:
        with self._lock:
            self._update()
            if self._move is not None:
                self._pos = self._pos_now()
                kind = self._move[5]
                self._move = None
                if kind == "HOMING":
                    self.homed = False

    def abort(self) -> None:
        """``ABORT``: stop in place now (any state) and forget the home position."""
        with self._lock:
            self._update()
            moving = self._move is not None
            if moving:
                self._pos = self._pos_now()
                self._move = None
            self.homed = False
            self.aborted = True
            self.aborts.append((time.monotonic(), self._pos, moving))

    def in_position(self) -> bool:
        return self.state() == "IDLE" and not self.aborted

    def clear(self) -> None:
        with self._lock:
            self._update()
            self.fault = "NONE"

    def set_speed(self, v: float) -> None:
        if not TURNTABLE_SPEED_DEG_S[0] <= v <= TURNTABLE_SPEED_DEG_S[1]:
            raise LineCommandError(LineError.OUT_OF_RANGE)
        self.speed = v

    def set_accel(self, a: float) -> None:
        if not TURNTABLE_ACCEL_DEG_S2[0] <= a <= TURNTABLE_ACCEL_DEG_S2[1]:
            raise LineCommandError(LineError.OUT_OF_RANGE)
        self.accel = a

    def status_text(self) -> str:
        st = self.state()
        pos = round(self.position_deg() * U)
        inpos = int(st == "IDLE" and not self.aborted)
        return f"STATE={st} POS={pos} INPOS={inpos} HOMED={int(self.homed)} FAULT={self.fault}"

    # ---- wire protocol (the command table, `LineDeviceModel.handle_line`)
    def _on_id(self) -> str:
        return f"OK MODEL={self.model} SN={self.serial} FW={self.firmware}"

    def _on_home(self) -> str:
        self.home()
        return "OK"

    def _on_move(self, pos: str) -> str:
        self.move(int_arg(pos) / U)
        return "OK"

    def _on_pos_query(self) -> str:
        return f"OK {round(self.position_deg() * U)}"

    def _on_status_query(self) -> str:
        return "OK " + self.status_text()

    def _on_speed(self, v: str) -> str:
        self.set_speed(int_arg(v) / U)
        return "OK"

    def _on_accel(self, a: str) -> str:
        self.set_accel(int_arg(a) / U)
        return "OK"

    def _on_speed_query(self) -> str:
        return f"OK {round(self.speed * U)}"

    def _on_accel_query(self) -> str:
        return f"OK {round(self.accel * U)}"

    def _on_stop(self) -> str:
        self.stop()
        return "OK"

    def _on_abort(self) -> str:
        self.abort()
        return "OK"

    def _on_clear(self) -> str:
        self.clear()
        return "OK"

    COMMANDS = {
        "ID?": (0, _on_id),
        "HOME": (0, _on_home),
        "MOVE": (1, _on_move),
        "POS?": (0, _on_pos_query),
        "STATUS?": (0, _on_status_query),
        "SPEED": (1, _on_speed),
        "ACCEL": (1, _on_accel),
        "SPEED?": (0, _on_speed_query),
        "ACCEL?": (0, _on_accel_query),
        "STOP": (0, _on_stop),
        "ABORT": (0, _on_abort),
        "CLEAR": (0, _on_clear),
    }


class SimTurntable(Turntable):
    """In-process `Turntable` backend over a `TurntableModel` (no bytes)."""

    def __init__(self, model: TurntableModel | None = None, name: str = "simulated turntable"):
        super().__init__(name)
        self.model = model or TurntableModel()

    def _call(self, fn, *args):
        try:
            return fn(*args)
        except LineCommandError as exc:
            raise DeviceRefused(self.name, f"refused: {format_error(exc.code)}", int(exc.code)) from None

    def _do_identity(self) -> Identity:
        return Identity(self.kind, self.model.model, self.model.serial, self.model.firmware, "sim://turntable")

    def _do_home(self) -> None:
        self._call(self.model.home)

    def _do_move(self, deg: float) -> None:
        self._call(self.model.move, round(deg * U) / U % 360.0)

    def _do_position(self) -> TurntablePosition:
        m = self.model
        st = m.state()
        return TurntablePosition(m.position_deg(), st == "IDLE" and not m.aborted, st, m.homed, m.fault)

    def _do_set_speed(self, v: float) -> None:
        self._call(self.model.set_speed, round(v * U) / U)

    def _do_set_accel(self, a: float) -> None:
        self._call(self.model.set_accel, round(a * U) / U)

    def _do_get_motion(self) -> dict:
        return {"speed_deg_s": self.model.speed, "accel_deg_s2": self.model.accel}

    def _do_stop(self) -> None:
        self.model.stop()

    def _do_abort(self) -> None:
        self.model.abort()

    def _do_clear(self) -> None:
        self.model.clear()
