"""Device interfaces.

One abstract class per device kind. Each public method validates its input (raising
`ConfigError` naming the device, the value and the accepted range) and calls a private
``_do_*`` hook that a backend implements: the real drivers over pyserial/pymodbus, the
camera backends, and the in-process simulators in ``sim.devices``.
"""
from __future__ import annotations

import abc
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from drivers.errors import ConfigError, DeviceAborted, DeviceFault, DeviceRefused, DeviceTimeout


@dataclass(frozen=True)
class Identity:
    """What a device says it is."""

    kind: str          # "trigger box", "light controller", "turntable", "camera"
    model: str
    serial: str
    firmware: str
    address: str       # URL / path / index it was reached at

    def __str__(self) -> str:
        return f"{self.kind} {self.model} s/n {self.serial} fw {self.firmware} at {self.address}"


class Device(abc.ABC):
    """Common part of every device: a name for messages, identity, state, close."""

    kind = "device"

    def __init__(self, name: str | None = None):
        self.name = name or self.kind

    def identity(self) -> Identity:
        return self._do_identity()

    def state(self) -> dict:
        """A JSON-able snapshot of the device's state (for selftest and capture.json)."""
        return self._do_state()

    def close(self) -> None:
        self._do_close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _bad(self, what: str) -> ConfigError:
        return ConfigError(self.name, what)

    def _ensure_ready(self) -> None:
        """Learn what validation needs from the device (e.g. its channel count); default none."""

    @abc.abstractmethod
    def _do_identity(self) -> Identity: ...

    @abc.abstractmethod
    def _do_state(self) -> dict: ...

    def _do_close(self) -> None:
        pass


# ------------------------------------------------------------------ trigger box
@dataclass(frozen=True)
class FireReport:
    """Completion of one fire sequence: ``seq`` counts fires since power-up."""

    seq: int
    channels: tuple[int, ...]
    delays_us: tuple[int, ...]
    t_fire: float          # host time.time() when FIRE was sent
    t_done: float          # host time.time() when completion arrived


class TriggerBox(Device):
    """A multi-channel trigger box: enable mask, per-channel delays, fire."""

    kind = "trigger box"
    channels = 8
    max_delay_us = 1_000_000
    pulse_range_us = (10, 100_000)

    def _check_channel(self, ch: int) -> int:
        self._ensure_ready()
        if not isinstance(ch, (int, np.integer)) or not 0 <= ch < self.channels:
            raise self._bad(f"channel {ch!r} does not exist, channels are 0..{self.channels - 1}")
        return int(ch)

    def set_enabled(self, channels: Iterable[int]) -> None:
        """Enable exactly these channels (all others disabled)."""
        mask = 0
        for ch in channels:
            mask |= 1 << self._check_channel(ch)
        self._do_set_mask(mask)

    def enabled(self) -> tuple[int, ...]:
        mask = self._do_get_mask()
        return tuple(c for c in range(self.channels) if mask >> c & 1)

    def set_delay(self, channel: int, delay_us: int) -> None:
        ch = self._check_channel(channel)
        if not isinstance(delay_us, (int, np.integer)) or not 0 <= delay_us <= self.max_delay_us:
            raise self._bad(f"delay {delay_us!r} us for channel {ch} outside [0, {self.max_delay_us}] us")
        self._do_set_delay(ch, int(delay_us))

    def delay(self, channel: int) -> int:
        return self._do_get_delay(self._check_channel(channel))

    def set_pulse(self, width_us: int) -> None:
        lo, hi = self.pulse_range_us
        if not isinstance(width_us, (int, np.integer)) or not lo <= width_us <= hi:
            raise self._bad(f"pulse width {width_us!r} us outside [{lo}, {hi}] us")
        self._do_set_pulse(int(width_us))

    def fire(self, timeout: float = 2.0, cancel: threading.Event | None = None) -> FireReport:
        """Fire every enabled channel (each after its delay); returns when the box reports done.

        `DeviceAborted` when the sequence was cut short (`abort`, the hardware e-stop input) or
        when ``cancel`` is set before the fire is sent (checked at the last moment, so a fire
        never starts after an abort that has been acknowledged).
        """
        if not timeout > 0:
            raise self._bad(f"fire timeout {timeout!r} s must be > 0")
        if cancel is not None and cancel.is_set():
            raise DeviceAborted(self.name, "fire not sent: an abort was requested")
        return self._do_fire(float(timeout), cancel)

    def abort(self) -> None:
        """Cut the fire sequence in progress short (channels not yet pulsed stay low); callable
        from any thread, also while another thread waits in `fire` (which then raises
        `DeviceAborted`). Harmless when idle."""
        self._do_abort()

    def estop_input(self) -> dict:
        """The hardware e-stop input: ``{"asserted": bool, "count": int}``; ``count`` counts
        the times it was asserted since power-up, so a press shorter than the polling interval
        is not missed. While it is asserted the box refuses to fire (``ERR 10 ESTOP``)."""
        return self._do_estop_input()

    def status(self) -> dict:
        return self._do_status()

    def save_settings(self) -> None:
        self._do_save()

    def _do_state(self) -> dict:
        st = self.status()
        st["delays_us"] = [self.delay(c) for c in range(self.channels)]
        try:
            st["estop_input"] = self.estop_input()["asserted"]
        except DeviceRefused as exc:
            if exc.code != 1:         # UNKNOWN_COMMAND: a firmware without the e-stop input
                raise
            st["estop_input"] = None
        return st

    @abc.abstractmethod
    def _do_set_mask(self, mask: int) -> None: ...
    @abc.abstractmethod
    def _do_get_mask(self) -> int: ...
    @abc.abstractmethod
    def _do_set_delay(self, channel: int, delay_us: int) -> None: ...
    @abc.abstractmethod
    def _do_get_delay(self, channel: int) -> int: ...
    @abc.abstractmethod
    def _do_set_pulse(self, width_us: int) -> None: ...
    @abc.abstractmethod
    def _do_fire(self, timeout: float, cancel: threading.Event | None) -> FireReport: ...
    @abc.abstractmethod
    def _do_abort(self) -> None: ...
    @abc.abstractmethod
    def _do_estop_input(self) -> dict: ...
    @abc.abstractmethod
    def _do_status(self) -> dict: ...
    @abc.abstractmethod
    def _do_save(self) -> None: ...


# ------------------------------------------------------------------ light controller
@dataclass(frozen=True)
class LightStatusReport:
    ready: bool
    faults: tuple[str, ...]            # "over-temperature", "open circuit on channel 2", ...
    temperature_c: float
    open_channels: tuple[int, ...] = ()


class LightController(Device):
    """A multi-channel LED controller: per channel on/off, intensity 0..1, strobe width."""

    kind = "light controller"
    channels = 4
    levels_step = 1e-3   # the device's intensity resolution (levels are quantised to this)

    def set_levels(self, levels: Sequence[float]) -> tuple[float, ...]:
        """Set every channel's intensity (0..1; 0 switches the channel off).

        Reads the values back and returns them as the device holds them (quantised).
        """
        levels = list(levels)
        self._ensure_ready()
        if len(levels) != self.channels:
            raise self._bad(f"{len(levels)} light levels given, the controller has {self.channels} channels")
        for i, v in enumerate(levels):
            if not isinstance(v, (int, float, np.floating, np.integer)) or not 0.0 <= float(v) <= 1.0 \
                    or math.isnan(float(v)):
                raise self._bad(f"level {v!r} for channel {i} outside [0, 1]")
        return self._do_set_levels([float(v) for v in levels])

    def levels(self) -> tuple[float, ...]:
        return self._do_get_levels()

    def idle(self) -> None:
        """All channels off."""
        self._ensure_ready()
        self._do_set_levels([0.0] * self.channels)

    def set_strobe(self, channel: int, width_us: int) -> None:
        self._ensure_ready()
        if not isinstance(channel, (int, np.integer)) or not 0 <= channel < self.channels:
            raise self._bad(f"channel {channel!r} does not exist, channels are 0..{self.channels - 1}")
        if not isinstance(width_us, (int, np.integer)) or not 0 <= width_us <= 60_000:
            raise self._bad(f"strobe width {width_us!r} us outside [0, 60000] us (0 = continuous)")
        self._do_set_strobe(int(channel), int(width_us))

    def status(self) -> LightStatusReport:
        return self._do_status()

    def check(self) -> LightStatusReport:
        """Raise `DeviceFault` when the controller reports a fault."""
        st = self.status()
        if st.faults:
            raise DeviceFault(self.name, "reports " + ", ".join(st.faults), st.faults)
        return st

    def clear_faults(self) -> None:
        self._do_clear_faults()

    def _do_state(self) -> dict:
        st = self.status()
        return {"ready": st.ready, "faults": list(st.faults), "temperature_c": st.temperature_c,
                "levels": list(self.levels())}

    @abc.abstractmethod
    def _do_set_levels(self, levels: list[float]) -> tuple[float, ...]: ...
    @abc.abstractmethod
    def _do_get_levels(self) -> tuple[float, ...]: ...
    @abc.abstractmethod
    def _do_set_strobe(self, channel: int, width_us: int) -> None: ...
    @abc.abstractmethod
    def _do_status(self) -> LightStatusReport: ...
    @abc.abstractmethod
    def _do_clear_faults(self) -> None: ...


# ------------------------------------------------------------------ turntable
@dataclass(frozen=True)
class TurntablePosition:
    deg: float
    in_position: bool
    state: str             # IDLE, MOVING, HOMING, FAULT
    homed: bool
    fault: str = "NONE"    # NONE, STALL, LIMIT


class Turntable(Device):
    """A rotary stage: home, absolute moves in degrees [0, 360), in-position, faults."""

    kind = "turntable"
    resolution_deg = 0.01
    speed_range = (0.1, 3600.0)
    accel_range = (0.1, 36000.0)
    poll_s = 0.005

    def home(self, timeout: float = 30.0, cancel: threading.Event | None = None) -> TurntablePosition:
        self._do_home()
        return self.wait_in_position(timeout, what="homing", cancel=cancel)

    def move_to(self, deg: float, wait: bool = True, timeout: float = 30.0,
                cancel: threading.Event | None = None) -> TurntablePosition | None:
        """Absolute move; ``deg`` is wrapped to [0, 360). Waits until in position by default
        (``cancel``: see `wait_in_position`). A move after an `abort` is refused until the
        axis is homed again (`DeviceRefused`, ``NOT_HOMED``)."""
        if not isinstance(deg, (int, float, np.floating, np.integer)) or not math.isfinite(float(deg)):
            raise self._bad(f"angle {deg!r} must be a finite number of degrees")
        target = float(deg) % 360.0
        try:
            self._do_move(target)
        except DeviceRefused as exc:
            if exc.code != 8:       # LineError.NOT_HOMED
                raise
            raise DeviceRefused(self.name, f"move to {target:.2f} deg refused: the axis is not homed "
                                "(never homed, or an abort / e-stop stopped it); home it before moving "
                                f"({exc.detail})", exc.code) from None
        if wait:
            return self.wait_in_position(timeout, target=target, cancel=cancel)
        return None

    def position(self) -> TurntablePosition:
        return self._do_position()

    def wait_in_position(self, timeout: float, target: float | None = None,
                         what: str = "move", cancel: threading.Event | None = None) -> TurntablePosition:
        """Poll until in position; `DeviceFault` on stall/limit, `DeviceTimeout` after ``timeout``.

        `DeviceAborted` when the axis stopped un-homed (an `abort`, the e-stop) or when
        ``cancel`` is set (checked at every poll; the caller stops the axis).
        """
        deadline = time.monotonic() + timeout
        aim = f" (target {target:.2f} deg)" if target is not None else ""
        while True:
            pos = self._do_position()
            if pos.state == "FAULT" or pos.fault != "NONE":
                raise DeviceFault(self.name, f"{what} failed: {pos.fault} fault at {pos.deg:.2f} deg{aim}",
                                  (pos.fault,))
            if pos.state == "IDLE" and not pos.homed:
                raise DeviceAborted(self.name, f"{what} stopped at {pos.deg:.2f} deg{aim} before it completed: "
                                    "the axis is not homed any more (aborted); home it before the next move")
            if pos.in_position:
                return pos
            if cancel is not None and cancel.is_set():
                raise DeviceAborted(self.name, f"{what} abandoned at {pos.deg:.2f} deg{aim}: an abort was requested")
            if time.monotonic() > deadline:
                raise DeviceTimeout(self.name, f"{what} not in position after {timeout:.3g} s "
                                    f"(at {pos.deg:.2f} deg, state {pos.state})")
            time.sleep(self.poll_s)

    def set_speed(self, deg_per_s: float) -> None:
        lo, hi = self.speed_range
        if not isinstance(deg_per_s, (int, float)) or not lo <= deg_per_s <= hi:
            raise self._bad(f"speed {deg_per_s!r} deg/s outside [{lo}, {hi}] deg/s")
        self._do_set_speed(float(deg_per_s))

    def set_accel(self, deg_per_s2: float) -> None:
        lo, hi = self.accel_range
        if not isinstance(deg_per_s2, (int, float)) or not lo <= deg_per_s2 <= hi:
            raise self._bad(f"acceleration {deg_per_s2!r} deg/s^2 outside [{lo}, {hi}] deg/s^2")
        self._do_set_accel(float(deg_per_s2))

    def motion(self) -> dict:
        """{'speed_deg_s': ..., 'accel_deg_s2': ...}"""
        return self._do_get_motion()

    def stop(self) -> None:
        """Controlled stop; the axis stays homed (a stopped homing leaves it un-homed)."""
        self._do_stop()

    def abort(self) -> None:
        """Emergency stop (``ABORT``): the axis stops in place, from any state, and is left
        un-homed: every move is refused (``NOT_HOMED``) until it is homed again. Callable from
        any thread, also while another one waits for a move (which then raises `DeviceAborted`)."""
        self._do_abort()

    def clear_fault(self) -> None:
        self._do_clear()

    def _do_state(self) -> dict:
        p = self.position()
        return {"deg": p.deg, "in_position": p.in_position, "state": p.state, "homed": p.homed,
                "fault": p.fault, **self.motion()}

    @abc.abstractmethod
    def _do_home(self) -> None: ...
    @abc.abstractmethod
    def _do_move(self, deg: float) -> None: ...
    @abc.abstractmethod
    def _do_position(self) -> TurntablePosition: ...
    @abc.abstractmethod
    def _do_set_speed(self, v: float) -> None: ...
    @abc.abstractmethod
    def _do_set_accel(self, a: float) -> None: ...
    @abc.abstractmethod
    def _do_get_motion(self) -> dict: ...
    @abc.abstractmethod
    def _do_stop(self) -> None: ...
    @abc.abstractmethod
    def _do_abort(self) -> None: ...
    @abc.abstractmethod
    def _do_clear(self) -> None: ...


# ------------------------------------------------------------------ camera
@dataclass(frozen=True)
class Shot:
    """What the rig tells a camera when arming it for one view."""

    view: str                 # "c03_t01"
    camera_index: int
    turntable_index: int
    turntable_deg: float
    t_armed: float = field(default_factory=time.time)


@dataclass
class Frame:
    """One delivered image: ``image`` is (H, W, 3) uint8 RGB."""

    image: np.ndarray
    timestamp: float
    exposure_us: float | None   # microseconds
    source: str = ""


class Camera(Device):
    """A camera fired by a trigger box channel (or free-running, for UVC backends)."""

    kind = "camera"

    def __init__(self, camera_id: str, trigger_channel: int | None = None, name: str | None = None):
        if not isinstance(camera_id, str) or not camera_id:
            raise ConfigError(name or "camera", f"camera id {camera_id!r} must be a non-empty string")
        super().__init__(name or f"camera {camera_id}")
        self.camera_id = camera_id
        self.trigger_channel = trigger_channel
        self._shot: Shot | None = None
        self._cancelled = threading.Event()

    def arm(self, shot: Shot) -> None:
        """Prepare to receive the image of ``shot``; the trigger fires after this returns."""
        self._shot = shot
        self._cancelled.clear()
        self._do_arm(shot)

    def cancel(self) -> None:
        """Give up the armed shot (an abort), from any thread: a `collect` waiting for it raises
        `DeviceAborted` where the backend polls (hot folder, VideoCapture); a `collect` not yet
        started raises at once."""
        self._cancelled.set()

    def collect(self, timeout: float = 5.0) -> Frame:
        """The image of the armed shot; `CameraTimeout` naming this camera when none comes."""
        if self._shot is None:
            raise self._bad("collect() called before arm()")
        if not timeout > 0:
            raise self._bad(f"collect timeout {timeout!r} s must be > 0")
        if self._cancelled.is_set():
            raise DeviceAborted(self.name, f"view {self._shot.view} not collected: the shot was cancelled")
        frame = self._do_collect(self._shot, float(timeout))
        img = frame.image
        if not (isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3):
            raise self._bad(f"backend delivered {getattr(img, 'shape', None)} "
                            f"{getattr(img, 'dtype', None)}, expected (H, W, 3) uint8")
        self._shot = None
        return frame

    @property
    def exposure_us(self) -> int | None:
        return self._do_get_exposure()

    def set_exposure(self, us: int) -> None:
        if not isinstance(us, (int, np.integer)) or not 1 <= us <= 10_000_000:
            raise self._bad(f"exposure {us!r} us outside [1, 10000000] us")
        self._do_set_exposure(int(us))

    def _do_state(self) -> dict:
        return {"camera_id": self.camera_id, "trigger_channel": self.trigger_channel,
                "exposure_us": self.exposure_us, "armed": self._shot is not None}

    def _do_get_exposure(self) -> int | None:
        return None

    def _do_set_exposure(self, us: int) -> None:
        raise self._bad("this camera backend does not set the exposure")

    @abc.abstractmethod
    def _do_arm(self, shot: Shot) -> None: ...
    @abc.abstractmethod
    def _do_collect(self, shot: Shot, timeout: float) -> Frame: ...
