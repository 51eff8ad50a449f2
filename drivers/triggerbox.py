"""Trigger box driver over the line protocol (``drivers/PROTOCOL.md``, trigger box)."""
from __future__ import annotations

import threading
import time

from drivers.errors import ProtocolError
from drivers.interfaces import FireReport, Identity, TriggerBox
from drivers.protocol import Reply
from drivers.line_device import LineDevice
from drivers.serial_line import int_or_fail, kv_or_fail


class SerialTriggerBox(LineDevice, TriggerBox):
    """A trigger box on a serial port or any pyserial URL (``socket://``, ``/dev/pts/N``).

    The port is opened on first use and reopened after the link dropped.
    """

    def __init__(self, url: str, timeout: float = 0.5, retries: int = 1, name: str | None = None):
        super().__init__(url, timeout=timeout, retries=retries, name=name)
        self._identity: Identity | None = None

    def _do_identity(self) -> Identity:
        def parse(r: Reply) -> Identity:
            kv = kv_or_fail(self.name, r, ("MODEL", "SN", "FW", "CH"))
            self.channels = int_or_fail(self.name, kv["CH"], "channel count")
            return Identity(self.kind, kv["MODEL"], kv["SN"], kv["FW"], self.url)

        self._identity = self.link.command("ID?", parse)
        return self._identity

    def _ensure_ready(self) -> None:
        if self._identity is None:
            self._do_identity()

    def _do_set_mask(self, mask: int) -> None:
        self.link.command(f"MASK {mask:02X}", self._ok)

    def _do_get_mask(self) -> int:
        return self.link.command("MASK?", lambda r: int_or_fail(self.name, r.data, "mask", 16))

    def _do_set_delay(self, channel: int, delay_us: int) -> None:
        self.link.command(f"DELAY {channel} {delay_us}", self._ok)

    def _do_get_delay(self, channel: int) -> int:
        return self.link.command(f"DELAY? {channel}", lambda r: int_or_fail(self.name, r.data, "delay"))

    def _do_set_pulse(self, width_us: int) -> None:
        self.link.command(f"PULSE {width_us}", self._ok)

    def _do_fire(self, timeout: float, cancel: threading.Event | None) -> FireReport:
        mask = self._do_get_mask()
        channels = tuple(c for c in range(self.channels) if mask >> c & 1)
        delays = tuple(self._do_get_delay(c) for c in channels)
        t0 = time.time()
        # Not retried: a second FIRE would expose the cameras twice. ``cancel`` is checked under
        # the link's write lock, the one `abort` takes: no FIRE leaves after an abort.
        seq = self.link.command("FIRE", lambda r: int_or_fail(self.name, r.data, "fire sequence number"),
                                idempotent=False, done=True, done_timeout=timeout, cancel=cancel)
        return FireReport(seq, channels, delays, t0, time.time())

    def _do_abort(self) -> None:
        # out of band while a FIRE awaits its completion (its reply is read by that thread)
        self.link.interrupt("ABORT", self._ok)

    def _do_estop_input(self) -> dict:
        def parse(r: Reply) -> dict:
            kv = kv_or_fail(self.name, r, ("STATE", "COUNT"))
            if kv["STATE"] not in ("0", "1"):
                raise ProtocolError(self.name, f"e-stop input state {kv['STATE']!r}, expected 0 or 1")
            return {"asserted": kv["STATE"] == "1", "count": int_or_fail(self.name, kv["COUNT"], "e-stop count")}

        return self.link.command("ESTOP?", parse)

    def _do_status(self) -> dict:
        def parse(r: Reply) -> dict:
            kv = kv_or_fail(self.name, r, ("STATE", "MASK", "PULSE", "FIRES"))
            return {"state": kv["STATE"], "mask": int_or_fail(self.name, kv["MASK"], "mask", 16),
                    "pulse_us": int_or_fail(self.name, kv["PULSE"], "pulse"),
                    "fires": int_or_fail(self.name, kv["FIRES"], "fire count")}

        return self.link.command("STATUS?", parse)

    def _do_save(self) -> None:
        self.link.command("SAVE", self._ok)
