"""A linked pair of pseudo-terminals (what ``socat -d -d pty,raw pty,raw`` makes).

Bytes written to one end's slave come out of the other's. Used to put a Modbus RTU server
on one tty and the driver on the other, with no serial hardware.
"""
from __future__ import annotations

import os
import select
import threading
import tty


class PtyPair:
    """Two ptys, ``a`` and ``b`` (device paths), bridged by a thread until `close`."""

    def __init__(self):
        self._ma, self._sa = os.openpty()
        self._mb, self._sb = os.openpty()
        for fd in (self._ma, self._sa, self._mb, self._sb):
            tty.setraw(fd)
        self.a = os.ttyname(self._sa)
        self.b = os.ttyname(self._sb)
        self.bytes_ab = 0
        self.bytes_ba = 0
        self.cut = False      # knob: while True, bytes are dropped both ways (cable cut)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pty pair", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        peers = {self._ma: self._mb, self._mb: self._ma}
        while not self._stop.is_set():
            try:
                r, _, _ = select.select(list(peers), [], [], 0.05)
            except (OSError, ValueError):
                return
            for fd in r:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue
                if not data or self.cut:
                    continue
                if fd == self._ma:
                    self.bytes_ab += len(data)
                else:
                    self.bytes_ba += len(data)
                try:
                    os.write(peers[fd], data)
                except OSError:
                    pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for fd in (self._ma, self._sa, self._mb, self._sb):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
