"""Serving a line-protocol device model on a pseudo-terminal or a TCP socket.

The transports apply the misbehaviour knobs (`Misbehaviour`) to every outgoing line, so
tests can make a device slow, drop or corrupt a reply, prefix garbage, split a reply in
two writes, go silent, or be unplugged and plugged back.
"""
from __future__ import annotations

import errno
import os
import select
import socket
import threading
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

from drivers.protocol import MAX_LINE, LineError, format_error


@dataclass
class Misbehaviour:
    """Knobs a test turns to make an emulated device misbehave (all off by default)."""

    delay_s: float = 0.0          # wait this long before each reply
    drop_replies: int = 0         # swallow the next n outgoing lines
    corrupt_replies: int = 0      # flip the high bit of one byte in the next n lines
    garbage: bytes = b""          # sent once, before the next line
    split_replies: bool = False   # send each line in two writes with a pause between
    silent: bool = False          # never answer

    def reset(self) -> None:
        self.__init__()


class LineModel(Protocol):
    def handle_line(self, line: str) -> str | None: ...
    def set_event_sink(self, sink: Callable[[str], None] | None) -> None: ...


class LineCommandError(Exception):
    """Raised by a model's command handler; becomes ``ERR <n> <NAME>``."""

    def __init__(self, code: LineError):
        self.code = code
        super().__init__(format_error(code))


def dispatch(model, line: bytes) -> str | None:
    """Decode one received line (terminator stripped) and run it on ``model``."""
    line = line.rstrip(b"\r")
    if not line:
        return None
    if len(line) > MAX_LINE:
        return format_error(LineError.LINE_TOO_LONG)
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        return format_error(LineError.UNKNOWN_COMMAND)
    if not text.isprintable():
        return format_error(LineError.UNKNOWN_COMMAND)
    try:
        return model.handle_line(text)
    except LineCommandError as exc:
        return format_error(exc.code)


class _Transport:
    """Common part: byte framing, knobs, the model's event sink."""

    def __init__(self, model, name: str):
        self.model = model
        self.name = name
        self.knobs = Misbehaviour()
        self.traffic: list[tuple[str, bytes]] = []   # ("rx"|"tx", bytes), for tests
        self._wlock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        model.set_event_sink(self.send_line)

    # ---- to override
    def _write(self, data: bytes) -> None:
        raise NotImplementedError

    # ---- outgoing
    def send_line(self, text: str) -> None:
        k = self.knobs
        if k.silent:
            return
        if k.delay_s:
            time.sleep(k.delay_s)
        data = text.encode("ascii") + b"\n"
        if k.drop_replies > 0:
            k.drop_replies -= 1
            return
        if k.corrupt_replies > 0:
            k.corrupt_replies -= 1
            i = min(len(data) - 2, max(0, len(data) // 2))
            data = data[:i] + bytes([data[i] | 0x80]) + data[i + 1:]
        if k.garbage:
            data, k.garbage = k.garbage + data, b""
        with self._wlock:
            self.traffic.append(("tx", data))
            try:
                if k.split_replies and len(data) > 2:
                    half = len(data) // 2
                    self._write(data[:half])
                    time.sleep(0.02)
                    self._write(data[half:])
                else:
                    self._write(data)
            except OSError:
                pass

    # ---- incoming
    def _feed(self, buf: bytearray, chunk: bytes) -> None:
        buf += chunk
        while b"\n" in buf:
            i = buf.index(b"\n")
            line = bytes(buf[:i])
            del buf[:i + 1]
            self.traffic.append(("rx", line + b"\n"))
            reply = dispatch(self.model, line)
            if reply is not None:
                self.send_line(reply)
        if len(buf) > 4 * MAX_LINE:            # never a line end: drop, answer once
            del buf[:]
            self.send_line(format_error(LineError.LINE_TOO_LONG))

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
            self._thread = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class PtyLineServer(_Transport):
    """Serves ``model`` on a pseudo-terminal; open `path` (or `link`) with pyserial.

    ``link``: a symlink kept pointing at the current pty, like a udev ``/dev/serial/by-id``
    name, so the device keeps its address across `unplug` / `plug`.
    """

    def __init__(self, model, name: str = "line device", link: str | Path | None = None):
        super().__init__(model, name)
        self.link = Path(link) if link else None
        self._master = self._slave = -1
        self.plug()

    @property
    def path(self) -> str:
        return str(self.link) if self.link else self._pts

    @property
    def url(self) -> str:
        return self.path

    def plug(self) -> None:
        if self._master >= 0:
            return
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)   # the device end: no echo, no line discipline
        tty.setraw(self._master)
        self._pts = os.ttyname(self._slave)
        if self.link:
            tmp = self.link.with_name(self.link.name + ".tmp")
            if tmp.is_symlink() or tmp.exists():
                tmp.unlink()
            tmp.symlink_to(self._pts)
            os.replace(tmp, self.link)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"{self.name} pty", daemon=True)
        self._thread.start()

    def unplug(self) -> None:
        """Close the pty, as when the USB cable is pulled: the open port sees EIO."""
        self.stop()
        for fd in (self._master, self._slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = -1
        if self.link and self.link.is_symlink():
            self.link.unlink()

    def close(self) -> None:
        self.unplug()

    def _write(self, data: bytes) -> None:
        if self._master >= 0:
            os.write(self._master, data)

    def _run(self) -> None:
        buf = bytearray()
        fd = self._master
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([fd], [], [], 0.05)
                if not r:
                    continue
                chunk = os.read(fd, 4096)
            except OSError as exc:
                if exc.errno in (errno.EIO, errno.EBADF):
                    time.sleep(0.01)
                    continue
                return
            if chunk:
                self._feed(buf, chunk)


class TcpLineServer(_Transport):
    """Serves ``model`` on a TCP port (``socket://127.0.0.1:<port>``), one client at a time."""

    def __init__(self, model, name: str = "line device", host: str = "127.0.0.1", port: int = 0):
        super().__init__(model, name)
        self.host = host
        self.port = port
        self._lsock: socket.socket | None = None
        self._client: socket.socket | None = None
        self.plug()

    @property
    def url(self) -> str:
        return f"socket://{self.host}:{self.port}"

    def plug(self) -> None:
        if self._lsock is not None:
            return
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, self.port))
        s.listen(4)
        self.port = s.getsockname()[1]
        self._lsock = s
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"{self.name} tcp", daemon=True)
        self._thread.start()

    def unplug(self) -> None:
        self.stop()
        for s in (self._client, self._lsock):
            if s is not None:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()
        self._client = self._lsock = None

    def close(self) -> None:
        self.unplug()

    def _write(self, data: bytes) -> None:
        if self._client is not None:
            self._client.sendall(data)

    def _run(self) -> None:
        lsock = self._lsock
        while not self._stop.is_set():
            r, _, _ = select.select([lsock], [], [], 0.05)
            if not r:
                continue
            try:
                client, _ = lsock.accept()
            except OSError:
                return
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            old, self._client = self._client, client
            if old is not None:
                old.close()
            buf = bytearray()
            while not self._stop.is_set():
                r, _, _ = select.select([client, lsock], [], [], 0.05)
                if lsock in r:       # a new client replaces this one
                    break
                if client not in r:
                    continue
                try:
                    chunk = client.recv(4096)
                except OSError:
                    chunk = b""
                if not chunk:
                    break
                self._feed(buf, chunk)
            if self._client is client:
                self._client = None
                client.close()
