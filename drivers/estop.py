"""The e-stop of the rig: an abort request (`Abort`) and stopping every device at once
(`emergency_stop`), from any thread, while a capture runs or not (see `drivers.rig`)."""
from __future__ import annotations

import threading
import time
from typing import Sequence

from drivers.errors import DriverError
from drivers.interfaces import Camera, LightController, TriggerBox, Turntable


class Abort(threading.Event):
    """An abort request: `trip` (from any thread) sets it with a reason; a capture checks it."""

    def __init__(self) -> None:
        super().__init__()
        self.reason = ""
        self.tripped_at: float | None = None    # time.monotonic() of the first trip

    def trip(self, reason: str = "abort requested") -> None:
        if not self.is_set():
            self.reason, self.tripped_at = reason, time.monotonic()
        self.set()


def abort_reason(ev: threading.Event) -> str:
    return getattr(ev, "reason", "") or "abort requested"


def emergency_stop(trigger: TriggerBox | None, turntable: Turntable | None, lights: LightController | None,
                   cameras: Sequence[Camera] = (), timeout: float = 3.0) -> list[str]:
    """Stop the devices now, each in its own thread: ``ABORT`` to the trigger box and to the
    turntable, all lights off, the cameras' shots cancelled. Callable from any thread while a
    capture runs. Returns the errors (a device that could not be stopped), never raises."""
    errors: list[str] = []
    for cam in cameras:
        cam.cancel()
    steps = [(f, d) for f, d in ((lambda d: d.abort(), trigger), (lambda d: d.abort(), turntable),
                                 (lambda d: d.idle(), lights)) if d is not None]

    def run(fn, dev) -> None:
        try:
            fn(dev)
        except DriverError as exc:
            errors.append(str(exc))
        except Exception as exc:  # noqa: BLE001 - one device's failure must not stop the others
            errors.append(f"{getattr(dev, 'name', dev)}: {type(exc).__name__}: {exc}")

    threads = [threading.Thread(target=run, args=step, daemon=True, name="emergency stop") for step in steps]
    for t in threads:
        t.start()
    end = time.monotonic() + timeout
    for t, (_, dev) in zip(threads, steps):
        t.join(max(0.0, end - time.monotonic()))
        if t.is_alive():
            errors.append(f"{dev.name}: no answer to the stop within {timeout:.3g} s")
    return errors
