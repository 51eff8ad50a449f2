"""The common part of the emulated line-protocol devices (trigger box, turntable).

A `LineDeviceModel` answers one received line through its command table, ``COMMANDS``: the
command word -> (number of arguments, handler). `handle_line` splits the line on single
spaces, answers ``ERR 1 UNKNOWN_COMMAND`` for a word not in the table and ``ERR 2
BAD_ARGUMENT`` for another number of arguments, else calls ``handler(model, *args)`` with the
arguments as text; the handler returns the reply line (None: it has sent its reply itself,
through the event sink) or raises `LineCommandError`.
"""
from __future__ import annotations

from typing import Callable

from drivers.protocol import LineError
from sim.devices.line import LineCommandError

Handler = Callable[..., "str | None"]


def int_arg(text: str, base: int = 10) -> int:
    """A command's integer argument: plain digits (and a sign in decimal), else
    ``BAD_ARGUMENT``."""
    try:
        if not text or text.strip() != text or text.startswith(("+", "-")) and base == 16:
            raise ValueError
        return int(text, base)
    except ValueError:
        raise LineCommandError(LineError.BAD_ARGUMENT) from None


class LineDeviceModel:
    """Base of a device model served by `sim.devices.line`: the command table and the event
    sink (where lines the device sends on its own, ``DONE <seq>``, go)."""

    #: command word -> (number of arguments, handler called as ``handler(model, *args)``)
    COMMANDS: dict[str, tuple[int, Handler]] = {}

    _sink: Callable[[str], None] | None = None

    def set_event_sink(self, sink: Callable[[str], None] | None) -> None:
        self._sink = sink

    def handle_line(self, text: str) -> str | None:
        """The reply to one received line (already decoded and checked by the transport)."""
        cmd, _, rest = text.partition(" ")
        args = rest.split(" ") if rest else []
        entry = self.COMMANDS.get(cmd)
        if entry is None:
            raise LineCommandError(LineError.UNKNOWN_COMMAND)
        nargs, handler = entry
        if len(args) != nargs:
            raise LineCommandError(LineError.BAD_ARGUMENT)
        return handler(self, *args)
