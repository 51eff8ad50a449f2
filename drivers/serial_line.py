"""The line-protocol link shared by the trigger box and turntable drivers (pyserial).

One command at a time (a lock spans the command and its answer, and for ``FIRE`` the
completion too), stale bytes flushed before each command, garbage lines skipped and
counted, idempotent commands retried once after a timeout or a garbled reply, and the port
reopened on the next command after the link dropped (cable unplugged and plugged back).
"""
from __future__ import annotations

import termios
import threading
import time
from typing import Callable, TypeVar

import serial

from drivers.errors import (DeviceDisconnected, DeviceNotFound, DeviceRefused, DeviceTimeout,
                            ProtocolError)
from drivers.protocol import DEFAULT_BAUD, MAX_LINE, LineError, Reply, parse_reply

T = TypeVar("T")


class LineLink:
    """A pyserial port speaking the station line protocol.

    Parameters
    ----------
    url : str
        A pyserial URL or device path: ``/dev/ttyACM0``, ``/dev/pts/5``, ``socket://host:port``,
        ``spy://...``, ``loop://``.
    name : str
        Device name used in every error message.
    timeout : float, s
        Time allowed for each reply line.
    retries : int
        Extra attempts for idempotent commands after a timeout or a garbled reply.
    """

    def __init__(self, url: str, name: str, timeout: float = 0.5, baudrate: int = DEFAULT_BAUD,
                 retries: int = 1):
        self.url = url
        self.name = name
        self.timeout = float(timeout)
        self.baudrate = baudrate
        self.retries = int(retries)
        self.warnings: list[str] = []
        self.reconnects = 0
        self._port: serial.SerialBase | None = None
        self._lock = threading.RLock()
        self._was_open = False

    # ---------------------------------------------------------------- port
    def open(self) -> None:
        with self._lock:
            if self._port is not None:
                return
            try:
                self._port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=self.timeout,
                                                   write_timeout=self.timeout)
            except (serial.SerialException, OSError, ValueError) as exc:
                if self._was_open:
                    raise DeviceDisconnected(self.name, f"cannot reopen {self.url} after the link dropped: {exc}") from exc
                raise DeviceNotFound(self.name, f"cannot open port {self.url!r}: {exc}") from exc
            if self._was_open:
                self.reconnects += 1
                self.warn(f"reconnected to {self.url}")
            self._was_open = True

    def close(self) -> None:
        with self._lock:
            port, self._port = self._port, None
            if port is not None:
                try:
                    port.close()
                except (serial.SerialException, OSError):
                    pass

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def warn(self, text: str) -> None:
        self.warnings.append(f"{self.name}: {text}")
        del self.warnings[:-50]

    def _dropped(self, exc: BaseException, doing: str) -> DeviceDisconnected:
        self.close()
        return DeviceDisconnected(self.name, f"link to {self.url} dropped while {doing}: {exc}")

    # ---------------------------------------------------------------- lines
    def _read_reply(self, deadline: float, command: str, kinds: tuple[str, ...]) -> Reply:
        """Read lines until one of ``kinds`` arrives; skip garbage; DeviceTimeout at the deadline."""
        port = self._port
        assert port is not None
        buf = b""
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                partial = f" (partial line {buf!r})" if buf else ""
                raise DeviceTimeout(self.name, f"no reply to {command!r} within {self.timeout:.3g} s{partial}")
            port.timeout = remaining
            try:
                chunk = port.read_until(b"\n", size=4 * MAX_LINE - len(buf))
            except (serial.SerialException, OSError, termios.error) as exc:
                raise self._dropped(exc, f"waiting for the reply to {command!r}") from exc
            buf += chunk
            if not buf.endswith(b"\n"):
                if len(buf) >= 4 * MAX_LINE:
                    self.warn(f"discarded {len(buf)} bytes without a line end")
                    buf = b""
                continue
            line, buf = buf[:-1], b""
            if not line.strip(b"\r"):
                continue
            reply = parse_reply(line)
            if reply is None:
                self.warn(f"discarded garbled line {line!r} while waiting for the reply to {command!r}")
                continue
            if reply.kind not in kinds:
                self.warn(f"discarded unexpected {line!r} while waiting for the reply to {command!r}")
                continue
            return reply

    def _exchange(self, command: str, done: bool, done_timeout: float) -> tuple[Reply, Reply | None]:
        self.open()
        port = self._port
        assert port is not None
        try:
            port.reset_input_buffer()
            port.write(command.encode("ascii") + b"\n")
            port.flush()
        except (serial.SerialException, OSError, termios.error) as exc:
            raise self._dropped(exc, f"sending {command!r}") from exc
        reply = self._read_reply(time.monotonic() + self.timeout, command, ("OK", "ERR"))
        if reply.kind == "ERR":
            try:
                name = LineError(reply.code).name
            except ValueError:
                name = f"unknown error {reply.code}"
            raise DeviceRefused(self.name, f"refused {command!r}: ERR {reply.code} {name}", reply.code)
        completion = None
        if done:
            completion = self._read_reply(time.monotonic() + done_timeout, command + " completion", ("DONE",))
            if completion.data != reply.data:
                raise ProtocolError(self.name, f"{command!r} acknowledged as {reply.data!r} "
                                    f"but completed as {completion.data!r}")
        return reply, completion

    def command(self, command: str, parse: Callable[[Reply], T] | None = None, idempotent: bool = True,
                done: bool = False, done_timeout: float = 2.0) -> T | Reply:
        """Send one command and return its parsed answer.

        ``parse`` turns the OK reply into a value and raises `ProtocolError` for a malformed one.
        ``done`` waits for the ``DONE <seq>`` completion after the acknowledgement.
        """
        if "\n" in command or len(command) > MAX_LINE:
            raise ProtocolError(self.name, f"command {command!r} is not one line of at most {MAX_LINE} characters")
        attempts = 1 + (self.retries if idempotent else 0)
        with self._lock:
            for attempt in range(attempts):
                try:
                    reply, _ = self._exchange(command, done, done_timeout)
                    return parse(reply) if parse else reply
                except (DeviceTimeout, ProtocolError) as exc:
                    if attempt + 1 >= attempts:
                        raise
                    self.warn(f"retrying {command!r} after: {exc.detail}")
        raise AssertionError("unreachable")


def kv_or_fail(name: str, reply: Reply, keys: tuple[str, ...]) -> dict[str, str]:
    """Parse ``K=V`` data and require every key of ``keys``."""
    from drivers.protocol import parse_kv

    kv = parse_kv(reply.data)
    missing = [k for k in keys if k not in kv]
    if missing:
        raise ProtocolError(name, f"reply {reply.data!r} lacks {', '.join(missing)}")
    return kv


def int_or_fail(name: str, text: str, what: str, base: int = 10) -> int:
    try:
        return int(text, base)
    except ValueError:
        raise ProtocolError(name, f"{what} {text!r} is not a number") from None
