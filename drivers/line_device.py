"""The common part of the drivers that speak the line protocol (``drivers/PROTOCOL.md``):
the trigger box (`drivers.triggerbox`) and the turntable (`drivers.turntable`).

A `LineDevice` reaches its device through one `LineLink` (opened on first use and reopened
after the link dropped), reports the link's warnings as its own, and checks the bare ``OK``
that most of its commands answer.
"""
from __future__ import annotations

from drivers.errors import ProtocolError
from drivers.interfaces import Device, Identity
from drivers.protocol import Reply
from drivers.serial_line import LineLink


class LineDevice(Device):
    """A device on a serial port or any pyserial URL (``socket://``, ``/dev/pts/N``).

    Put it before the device interface among the bases (``class SerialTurntable(LineDevice,
    Turntable)``); its default name is the interface's ``kind`` and the URL.
    """

    def __init__(self, url: str, timeout: float = 0.5, retries: int = 1, name: str | None = None):
        super().__init__(name or f"{self.kind} {url}")
        self.url = url
        self.link = LineLink(url, self.name, timeout=timeout, retries=retries)

    @property
    def warnings(self) -> list[str]:
        return self.link.warnings

    def connect(self) -> Identity:
        self.link.open()
        return self.identity()

    def _ok(self, r: Reply) -> None:
        if r.data:
            raise ProtocolError(self.name, f"expected a bare OK, got 'OK {r.data}'")

    def _do_close(self) -> None:
        self.link.close()
