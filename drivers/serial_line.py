"""The line-protocol link shared by the trigger box and turntable drivers (pyserial).

One command at a time (a lock spans the command and its answer, and for ``FIRE`` the
completion too), stale bytes flushed before each command, garbage lines skipped and
counted, idempotent commands retried once after a timeout or a garbled reply, and the port
reopened on the next command after the link dropped (cable unplugged and plugged back).

The one exception to one-at-a-time is `LineLink.interrupt` (``ABORT``, the e-stop): sent at
once from any thread, out of band while a ``FIRE`` awaits its completion (the thread
awaiting it then reads the abort's reply too, so the line stays in step), else as soon as
the command in progress is answered.
"""
from __future__ import annotations

import termios
import threading
import time
from typing import Callable, TypeVar

import serial

from drivers.errors import (DeviceAborted, DeviceDisconnected, DeviceNotFound, DeviceRefused, DeviceTimeout,
                            ProtocolError)
from drivers.protocol import ABORT_COMMAND, DEFAULT_BAUD, MAX_LINE, LineError, Reply, parse_kv, parse_reply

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
        # Out-of-band commands (`interrupt`): the write lock guards every write and the two
        # fields below; ``_awaiting`` is the command whose completion is being read (FIRE),
        # ``_oob`` counts the out-of-band commands written meanwhile whose replies are due.
        self._wlock = threading.Lock()
        self._awaiting: str | None = None
        self._oob = 0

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

    def _exchange(self, command: str, done: bool, done_timeout: float,
                  cancel: threading.Event | None = None) -> tuple[Reply, Reply | None]:
        self.open()
        port = self._port
        assert port is not None
        try:
            with self._wlock:
                if cancel is not None and cancel.is_set():
                    # checked under the write lock: an abort either sees this command awaiting
                    # its completion (and cuts it) or this command sees the abort (and is not sent)
                    raise DeviceAborted(self.name, f"{command!r} not sent: an abort was requested")
                port.reset_input_buffer()
                port.write(command.encode("ascii") + b"\n")
                port.flush()
                if done:
                    self._awaiting = command
        except (serial.SerialException, OSError, termios.error) as exc:
            raise self._dropped(exc, f"sending {command!r}") from exc
        try:
            reply = self._read_reply(time.monotonic() + self.timeout, command, ("OK", "ERR"))
            if reply.kind == "ERR":
                try:
                    name = LineError(reply.code).name
                except ValueError:
                    name = f"unknown error {reply.code}"
                raise DeviceRefused(self.name, f"refused {command!r}: ERR {reply.code} {name}", reply.code)
            completion = None
            if done:
                completion = self._read_completion(time.monotonic() + done_timeout, command)
                if completion.data != reply.data:
                    raise ProtocolError(self.name, f"{command!r} acknowledged as {reply.data!r} "
                                        f"but completed as {completion.data!r}")
                if completion.kind == "ABORTED":
                    raise DeviceAborted(self.name, f"{command} {reply.data} was cut short (ABORTED {completion.data}): "
                                        "an abort or the hardware e-stop input stopped it")
            return reply, completion
        finally:
            if done:
                self._settle_oob()

    def _read_completion(self, deadline: float, command: str) -> Reply:
        """``DONE``/``ABORTED`` of ``command``; the replies of out-of-band commands that arrive
        first are taken as theirs."""
        while True:
            r = self._read_reply(deadline, command + " completion", ("DONE", "ABORTED", "OK", "ERR"))
            if r.kind in ("DONE", "ABORTED"):
                return r
            with self._wlock:
                if self._oob > 0:
                    self._oob -= 1
                    continue
            self.warn(f"discarded unexpected {r.kind} {r.data!r} while waiting for the completion of {command!r}")

    def _settle_oob(self) -> None:
        """After a completion: read the replies still due to out-of-band commands."""
        with self._wlock:
            self._awaiting = None
            due, self._oob = self._oob, 0
        for _ in range(due):
            if self._port is None:
                return
            try:
                self._read_reply(time.monotonic() + self.timeout, ABORT_COMMAND, ("OK", "ERR"))
            except DeviceTimeout:
                self.warn(f"no reply to an out-of-band {ABORT_COMMAND!r} within {self.timeout:.3g} s")
            except DeviceDisconnected:
                return

    def command(self, command: str, parse: Callable[[Reply], T] | None = None, idempotent: bool = True,
                done: bool = False, done_timeout: float = 2.0, cancel: threading.Event | None = None) -> T | Reply:
        """Send one command and return its parsed answer.

        ``parse`` turns the OK reply into a value and raises `ProtocolError` for a malformed one.
        ``done`` waits for the ``DONE <seq>`` completion after the acknowledgement (`DeviceAborted`
        when it comes as ``ABORTED <seq>``). ``cancel``: when set, the command is not sent
        (`DeviceAborted`); checked at the last moment, under the lock an `interrupt` takes.
        """
        if "\n" in command or len(command) > MAX_LINE:
            raise ProtocolError(self.name, f"command {command!r} is not one line of at most {MAX_LINE} characters")
        attempts = 1 + (self.retries if idempotent else 0)
        with self._lock:
            for attempt in range(attempts):
                try:
                    reply, _ = self._exchange(command, done, done_timeout, cancel)
                    return parse(reply) if parse else reply
                except (DeviceTimeout, ProtocolError) as exc:
                    if attempt + 1 >= attempts:
                        raise
                    self.warn(f"retrying {command!r} after: {exc.detail}")
        raise AssertionError("unreachable")

    def interrupt(self, command: str = ABORT_COMMAND, parse: Callable[[Reply], T] | None = None,
                  wait_s: float | None = None) -> T | Reply | None:
        """Send ``command`` (``ABORT``) now, from any thread.

        While a ``FIRE`` awaits its completion the line is written out of band (the protocol
        allows ``ABORT`` then) and None is returned: the thread awaiting the completion reads
        its reply. Otherwise it is sent as an ordinary (retried) command as soon as the command
        in progress is answered; `DeviceTimeout` when the link stays busy for ``wait_s``
        (default: as long as a command and its retries may take).
        """
        wait = self.timeout * (1 + self.retries) + 0.1 if wait_s is None else float(wait_s)
        deadline = time.monotonic() + wait
        while True:
            with self._wlock:
                port = self._port
                if self._awaiting is not None and port is not None:
                    try:
                        port.write(command.encode("ascii") + b"\n")
                        port.flush()
                    except (serial.SerialException, OSError, termios.error) as exc:
                        raise DeviceDisconnected(self.name, f"link to {self.url} dropped while sending "
                                                 f"{command!r}: {exc}") from exc
                    self._oob += 1
                    return None
            if self._lock.acquire(timeout=0.002):
                try:
                    return self.command(command, parse)
                finally:
                    self._lock.release()
            if time.monotonic() > deadline:
                raise DeviceTimeout(self.name, f"could not send {command!r}: the link stayed busy for {wait:.3g} s")


def kv_or_fail(name: str, reply: Reply, keys: tuple[str, ...]) -> dict[str, str]:
    """Parse ``K=V`` data and require every key of ``keys``."""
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
