"""Trigger box emulator: the device model, its line-protocol face and an in-process backend.

`TriggerBoxModel` holds the state (mask, delays, pulse width, fire counter); its command
table (`LineDeviceModel.handle_line`) implements the wire protocol of ``drivers/PROTOCOL.md``;
`SimTriggerBox` is the `drivers.TriggerBox` backend that calls the model directly (no bytes). Fire listeners are
called once per channel at its delay (``listener(channel, seq, t)``), which is how the
simulated cameras know when they were exposed.

``ABORT`` (and asserting the hardware e-stop input, `TriggerBoxModel.set_estop_input`, which
tests call as an operator would press the button wired to the box) cuts a sequence in
progress: the channels not yet pulsed stay low and it completes with ``ABORTED <seq>``.
While the input is asserted ``FIRE`` answers ``ERR 10 ESTOP``. ``aborts`` records the
monotonic time of every abort.
"""
from __future__ import annotations

import threading
import time
from typing import Callable

from drivers.errors import DeviceAborted, DeviceRefused, DeviceTimeout
from drivers.interfaces import FireReport, Identity, TriggerBox
from drivers.protocol import (TRIGGER_CHANNELS, TRIGGER_MAX_DELAY_US, TRIGGER_PULSE_US, LineError,
                              format_error)
from sim.devices.line import LineCommandError
from sim.devices.line_model import LineDeviceModel, int_arg

FireListener = Callable[[int, int, float], None]


class TriggerBoxModel(LineDeviceModel):
    """State and behaviour of an 8-channel trigger box."""

    model = "CSTB-8"
    firmware = "1.3.0"

    def __init__(self, serial: str = "TB0001", channels: int = TRIGGER_CHANNELS):
        self.serial = serial
        self.channels = channels
        self.mask = (1 << channels) - 1
        self.delays = [0] * channels
        self.pulse_us = 1000
        self.fires = 0
        self.saved: dict | None = None
        self.storage_fails = False       # knob: SAVE answers ERR 7
        self.busy = False
        self.estop_asserted = False      # the hardware e-stop input (set_estop_input)
        self.estop_count = 0             # times it was asserted since power-up
        self.aborts: list[float] = []    # monotonic time of every ABORT (and e-stop input)
        self.aborted_seqs: list[int] = []
        self._sink: Callable[[str], None] | None = None
        self._listeners: list[FireListener] = []
        # re-entrant: fire listeners run under it and may assert the e-stop input
        self._lock = threading.RLock()
        self._done = threading.Condition(self._lock)
        self._cut = threading.Event()    # set when the sequence in progress is cut short
        self._seq = 0

    # ---- events (`set_event_sink`: `LineDeviceModel`)
    def add_fire_listener(self, fn: FireListener) -> None:
        self._listeners.append(fn)

    def remove_fire_listener(self, fn: FireListener) -> None:
        if fn in self._listeners:
            self._listeners.remove(fn)

    # ---- API (raises LineCommandError)
    def set_mask(self, mask: int) -> None:
        if not 0 <= mask < 1 << self.channels:
            raise LineCommandError(LineError.OUT_OF_RANGE)
        self._idle_or_busy()
        self.mask = mask

    def set_delay(self, ch: int, us: int) -> None:
        if not 0 <= ch < self.channels or not 0 <= us <= TRIGGER_MAX_DELAY_US:
            raise LineCommandError(LineError.OUT_OF_RANGE)
        self._idle_or_busy()
        self.delays[ch] = us

    def get_delay(self, ch: int) -> int:
        if not 0 <= ch < self.channels:
            raise LineCommandError(LineError.OUT_OF_RANGE)
        return self.delays[ch]

    def set_pulse(self, us: int) -> None:
        if not TRIGGER_PULSE_US[0] <= us <= TRIGGER_PULSE_US[1]:
            raise LineCommandError(LineError.OUT_OF_RANGE)
        self._idle_or_busy()
        self.pulse_us = us

    def _idle_or_busy(self) -> None:
        if self.busy:
            raise LineCommandError(LineError.BUSY)

    def _check_can_fire(self) -> None:
        """Refuse a fire while busy, with the e-stop asserted or with no channel enabled."""
        self._idle_or_busy()
        if self.estop_asserted:
            raise LineCommandError(LineError.ESTOP)
        if self.mask == 0:
            raise LineCommandError(LineError.NO_CHANNELS)

    def fire(self) -> int:
        """Start a fire sequence; returns its number. Completion is `wait_done` / ``DONE <seq>``."""
        with self._lock:
            self._check_can_fire()
            self.fires += 1
            seq = self._seq = self.fires
            self.busy = True
            self._cut = cut = threading.Event()
        plan = sorted((self.delays[c], c) for c in range(self.channels) if self.mask >> c & 1)
        threading.Thread(target=self._run_fire, args=(seq, plan, cut), daemon=True,
                         name="trigger box fire").start()
        return seq

    def _run_fire(self, seq: int, plan: list[tuple[int, int]], cut: threading.Event) -> None:
        with self._lock:       # the delays count from when the FIRE handler is done (its ack sent)
            t0 = time.monotonic()
        for delay_us, ch in plan:
            wait = t0 + delay_us * 1e-6 - time.monotonic()
            if wait > 0 and cut.wait(wait):
                return
            with self._lock:               # an abort cannot slip between this check and the pulse
                if cut.is_set():
                    return
                t = time.time()
                for fn in list(self._listeners):
                    fn(ch, seq, t)
        wait = t0 + (plan[-1][0] + self.pulse_us) * 1e-6 - time.monotonic()
        if wait > 0 and cut.wait(wait):
            return
        with self._lock:
            if cut.is_set():
                return
            self.busy = False
            self._done.notify_all()
            if self._sink:                 # under the lock: DONE always precedes a later ABORT's OK
                self._sink(f"DONE {seq}")

    def _cut_sequence(self) -> None:
        """Cut the sequence in progress short (lock held): ``ABORTED <seq>``."""
        self.aborts.append(time.monotonic())
        if not self.busy:
            return
        self._cut.set()
        self.busy = False
        self.aborted_seqs.append(self._seq)
        self._done.notify_all()
        if self._sink:
            self._sink(f"ABORTED {self._seq}")

    def abort(self) -> None:
        """``ABORT``: cut the sequence in progress (if any) short. Accepted in every state."""
        with self._lock:
            self._cut_sequence()

    def set_estop_input(self, asserted: bool) -> None:
        """The hardware e-stop input (the button wired to the box): asserting it cuts a
        sequence in progress and makes FIRE answer ``ERR 10 ESTOP`` until it is released."""
        with self._lock:
            if asserted and not self.estop_asserted:
                self.estop_count += 1
            self.estop_asserted = bool(asserted)
            if asserted:
                self._cut_sequence()

    def estop_text(self) -> str:
        return f"STATE={int(self.estop_asserted)} COUNT={self.estop_count}"

    def wait_done(self, timeout: float) -> bool:
        with self._lock:
            return self._done.wait_for(lambda: not self.busy, timeout)

    def save(self) -> None:
        if self.storage_fails:
            raise LineCommandError(LineError.STORAGE)
        self.saved = {"mask": self.mask, "delays": list(self.delays), "pulse_us": self.pulse_us}

    def status_text(self) -> str:
        state = "BUSY" if self.busy else "IDLE"
        return f"STATE={state} MASK={self.mask:02X} PULSE={self.pulse_us} FIRES={self.fires}"

    # ---- wire protocol (the command table, `LineDeviceModel.handle_line`)
    def _on_id(self) -> str:
        return f"OK MODEL={self.model} SN={self.serial} FW={self.firmware} CH={self.channels}"

    def _on_mask(self, mask: str) -> str:
        if len(mask) > 4:
            raise LineCommandError(LineError.BAD_ARGUMENT)
        self.set_mask(int_arg(mask, 16))
        return "OK"

    def _on_mask_query(self) -> str:
        return f"OK {self.mask:02X}"

    def _on_delay(self, ch: str, us: str) -> str:
        self.set_delay(int_arg(ch), int_arg(us))
        return "OK"

    def _on_delay_query(self, ch: str) -> str:
        return f"OK {self.get_delay(int_arg(ch))}"

    def _on_pulse(self, us: str) -> str:
        self.set_pulse(int_arg(us))
        return "OK"

    def _on_pulse_query(self) -> str:
        return f"OK {self.pulse_us}"

    def _on_fire(self) -> None:
        # The acknowledgement leaves before the sequence starts, so it precedes DONE.
        with self._lock:
            self._check_can_fire()
            if self._sink:
                self._sink(f"OK {self.fires + 1}")
            self.fire()
        return None

    def _on_abort(self) -> str:
        self.abort()           # ABORTED <seq> (if a sequence was cut) leaves before this OK
        return "OK"

    def _on_estop_query(self) -> str:
        return "OK " + self.estop_text()

    def _on_status_query(self) -> str:
        return "OK " + self.status_text()

    def _on_save(self) -> str:
        self.save()
        return "OK"

    COMMANDS = {
        "ID?": (0, _on_id),
        "MASK": (1, _on_mask),
        "MASK?": (0, _on_mask_query),
        "DELAY": (2, _on_delay),
        "DELAY?": (1, _on_delay_query),
        "PULSE": (1, _on_pulse),
        "PULSE?": (0, _on_pulse_query),
        "FIRE": (0, _on_fire),
        "ABORT": (0, _on_abort),
        "ESTOP?": (0, _on_estop_query),
        "STATUS?": (0, _on_status_query),
        "SAVE": (0, _on_save),
    }


class SimTriggerBox(TriggerBox):
    """In-process `TriggerBox` backend over a `TriggerBoxModel` (no bytes)."""

    def __init__(self, model: TriggerBoxModel | None = None, name: str = "simulated trigger box"):
        super().__init__(name)
        self.model = model or TriggerBoxModel()
        self.channels = self.model.channels

    def _call(self, fn, *args):
        try:
            return fn(*args)
        except LineCommandError as exc:
            raise DeviceRefused(self.name, f"refused: {format_error(exc.code)}", int(exc.code)) from None

    def _do_identity(self) -> Identity:
        m = self.model
        return Identity(self.kind, m.model, m.serial, m.firmware, "sim://triggerbox")

    def _do_set_mask(self, mask: int) -> None:
        self._call(self.model.set_mask, mask)

    def _do_get_mask(self) -> int:
        return self.model.mask

    def _do_set_delay(self, channel: int, delay_us: int) -> None:
        self._call(self.model.set_delay, channel, delay_us)

    def _do_get_delay(self, channel: int) -> int:
        return self._call(self.model.get_delay, channel)

    def _do_set_pulse(self, width_us: int) -> None:
        self._call(self.model.set_pulse, width_us)

    def _do_fire(self, timeout: float, cancel: threading.Event | None) -> FireReport:
        m = self.model
        channels = tuple(c for c in range(m.channels) if m.mask >> c & 1)
        delays = tuple(m.delays[c] for c in channels)
        t0 = time.time()
        with m._lock:          # the lock ABORT takes: no fire starts after an abort
            if cancel is not None and cancel.is_set():
                raise DeviceAborted(self.name, "fire not sent: an abort was requested")
            seq = self._call(m.fire)
        if not m.wait_done(timeout):
            raise DeviceTimeout(self.name, f"fire {seq} not completed within {timeout:.3g} s")
        if seq in m.aborted_seqs:
            raise DeviceAborted(self.name, f"fire {seq} was cut short: an abort or the hardware e-stop "
                                "input stopped it")
        return FireReport(seq, channels, delays, t0, time.time())

    def _do_abort(self) -> None:
        self.model.abort()

    def _do_estop_input(self) -> dict:
        return {"asserted": self.model.estop_asserted, "count": self.model.estop_count}

    def _do_status(self) -> dict:
        m = self.model
        return {"state": "BUSY" if m.busy else "IDLE", "mask": m.mask, "pulse_us": m.pulse_us,
                "fires": m.fires}

    def _do_save(self) -> None:
        self._call(self.model.save)
