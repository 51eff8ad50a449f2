"""The rig: owns the devices and runs one capture (paper, section 3.2).

Sequence: home the turntable, lights to the capture preset, wait for settle, then for each
turntable position: move and wait until in position, arm every camera, fire (all channels
together or in a programmed sequence), collect one image per camera with a timeout. The
lights go back to idle at the end and on any error, and also when the rig has been idle
for ``idle_after_s``. Every image is written to ``images/<view>.png`` as soon as it arrives
and ``capture.json`` is written in every case (``status`` ok / failed / aborted, with the
error), so nothing already captured is lost.

Abort (the e-stop): `Rig.capture` takes an ``abort`` event (an `Abort`), checked before every
step, between the frames and while the turntable moves; `Rig.abort` (or `emergency_stop`,
from any thread) sets it and at once sends ``ABORT`` to the trigger box (the sequence in
progress is cut, no FIRE leaves after it) and to the turntable (it stops in place and needs
homing), switches the lights off and cancels the cameras' shots. The capture then stops at
its next check, without collecting a further image, and raises `CaptureAborted`; its
``capture.json`` says ``status: "aborted"`` and keeps the views taken so far.
"""
from __future__ import annotations

import datetime as _dt
import json
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from drivers.errors import CameraTimeout, CaptureAborted, CaptureError, ConfigError, DeviceAborted, DriverError
from drivers.interfaces import Camera, LightController, Shot, TriggerBox, Turntable
from rigformat import RigDescription, write_rig


def view_name(camera_index: int, turntable_index: int) -> str:
    """``c<CC>_t<PP>`` (capture folder contract)."""
    return f"c{camera_index:02d}_t{turntable_index:02d}"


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


def _now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def write_png(path: Path, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB image as 8-bit PNG."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1])):
        raise OSError(f"could not write {path}")


@dataclass
class CapturePlan:
    """How one capture runs.

    Attributes
    ----------
    angles_deg : turntable positions, degrees, in capture order.
    light_levels : capture preset, one level 0..1 per light channel (None: all channels 1.0).
    idle_levels : levels when idle (None: all off).
    settle_s : wait after the lights change, before the first exposure.
    trigger_mode : ``"together"`` (every camera channel at once) or ``"sequence"``
        (each channel after its delay in ``channel_delays_us``).
    channel_delays_us : trigger channel -> delay in microseconds, for ``"sequence"``.
    pulse_us : trigger pulse width, microseconds.
    fire_timeout_s, image_timeout_s, move_timeout_s, home_timeout_s : timeouts, seconds.
    home : home the turntable before the first position.
    """

    angles_deg: list[float] = field(default_factory=lambda: [0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0])
    light_levels: list[float] | None = None
    idle_levels: list[float] | None = None
    settle_s: float = 0.2
    trigger_mode: str = "together"
    channel_delays_us: dict[int, int] = field(default_factory=dict)
    pulse_us: int = 1000
    fire_timeout_s: float = 2.0
    image_timeout_s: float = 5.0
    move_timeout_s: float = 30.0
    home_timeout_s: float = 60.0
    home: bool = True

    def validate(self) -> None:
        if not self.angles_deg:
            raise ConfigError("capture plan", "angles_deg is empty; give at least one turntable position")
        if self.trigger_mode not in ("together", "sequence"):
            raise ConfigError("capture plan", f"trigger_mode {self.trigger_mode!r}: expected 'together' or 'sequence'")
        for name in ("settle_s", "fire_timeout_s", "image_timeout_s", "move_timeout_s", "home_timeout_s"):
            if not getattr(self, name) >= 0:
                raise ConfigError("capture plan", f"{name} {getattr(self, name)!r} must be >= 0")


@dataclass
class CaptureResult:
    folder: Path
    views: list[dict]
    light_levels: list[float]
    warnings: list[str]
    duration_s: float


class Rig:
    """The trigger box, light controller, turntable and cameras of one station.

    ``cameras[i]`` is camera index ``i`` (view names ``c<ii>_t<pp>``); each camera fires on
    its ``trigger_channel`` (default: its index modulo the trigger box's channel count; one
    channel may drive several cameras).
    """

    def __init__(self, trigger: TriggerBox, lights: LightController, turntable: Turntable,
                 cameras: Sequence[Camera], plan: CapturePlan | None = None, idle_after_s: float = 120.0,
                 simulated: bool | None = None):
        """``simulated``: what capture.json says (None: whether a camera is a simulator's, ``sim.*``)."""
        if not cameras:
            raise ConfigError("rig", "no cameras given")
        self.trigger = trigger
        self.lights = lights
        self.turntable = turntable
        self.cameras = list(cameras)
        for i, cam in enumerate(self.cameras):
            if cam.trigger_channel is None:      # several cameras may share a channel
                cam.trigger_channel = i % trigger.channels
        chans = [c.trigger_channel for c in self.cameras]
        self.plan = plan or CapturePlan()
        self.idle_after_s = float(idle_after_s)
        self._lock = threading.Lock()
        self._idle_timer: threading.Timer | None = None
        self._channels = sorted(set(chans))
        # a camera may carry its rig index (``camera_index``), else its position in the list
        self._indices = [int(getattr(c, "camera_index", i)) for i, c in enumerate(self.cameras)]
        if len(set(self._indices)) != len(self._indices):
            raise ConfigError("rig", f"camera indices {self._indices} are not unique")
        self.last_idle_error: DriverError | None = None
        self.simulated = bool(simulated) if simulated is not None else \
            any(type(c).__module__.split(".")[0] == "sim" for c in self.cameras)
        self._abort: threading.Event | None = None   # the capture in progress's

    # ---------------------------------------------------------------- lights and idle
    def _cancel_idle(self) -> None:
        if self._idle_timer is not None:
            self._idle_timer.cancel()
            self._idle_timer = None

    def _arm_idle(self) -> None:
        self._cancel_idle()
        if self.idle_after_s > 0:
            self._idle_timer = threading.Timer(self.idle_after_s, self._idle_now)
            self._idle_timer.daemon = True
            self._idle_timer.start()

    def _idle_levels(self, plan: CapturePlan) -> list[float]:
        return list(plan.idle_levels) if plan.idle_levels is not None else [0.0] * self.lights.channels

    def _idle_now(self) -> None:
        try:
            self.lights_idle()
        except DriverError as exc:
            self.last_idle_error = exc

    def lights_idle(self) -> None:
        self._cancel_idle()
        levels = self._idle_levels(self.plan)
        if any(levels):
            self.lights.set_levels(levels)
        else:
            self.lights.idle()

    def lights_on(self, levels: Sequence[float] | None = None) -> tuple[float, ...]:
        """Lights to ``levels`` (default: the plan's preset); they go idle after ``idle_after_s``."""
        out = self.lights.set_levels(self._preset(self.plan) if levels is None else list(levels))
        self._arm_idle()
        return out

    def _preset(self, plan: CapturePlan) -> list[float]:
        return list(plan.light_levels) if plan.light_levels is not None else [1.0] * self.lights.channels

    # ---------------------------------------------------------------- capture
    def capture(self, out_dir: str | Path, product: str | None = None, seed: int | None = None,
                plan: CapturePlan | None = None, calibration: RigDescription | None = None, sku: str | None = None,
                light_names: Sequence[str] | None = None,
                on_frame: Callable[[Path, np.ndarray], None] | None = None,
                abort: threading.Event | None = None) -> CaptureResult:
        """Run one capture into ``out_dir`` (``images/``, ``capture.json``, and with a
        ``calibration`` (the rig's `rigformat.RigDescription`) its ``rig.json``).

        ``light_names`` name the light channels in capture.json (default: from the calibration's
        ``lights``, else ``ch<n>``). ``on_frame(path, rgb)`` is called with every image once it
        is written (the station keeps the decoded frames for the stages after the capture); an
        error it raises is a warning in capture.json, never a failed capture. Raises
        `CaptureError` (``device`` = the failing device, ``captured`` = views saved).

        ``abort`` (an `Abort` or any event; default a fresh one that `abort` sets): checked
        before every step and frame; once set the capture stops, takes no further frame and
        raises `CaptureAborted` (capture.json ``status: "aborted"``, the views so far kept).
        """
        plan = plan or self.plan
        plan.validate()
        out = Path(out_dir)
        (out / "images").mkdir(parents=True, exist_ok=True)
        if calibration is not None:
            write_rig(out / "rig.json", calibration)
        if light_names is None and calibration is not None:
            named = {li.channel: li.name for li in calibration.lights or ()}
            light_names = [named.get(c, f"ch{c}") for c in range(self.lights.channels)]
        with self._lock:
            self._cancel_idle()
            self._abort = ev = abort if abort is not None else Abort()
            try:
                return self._capture(out, product, sku, seed, plan, list(light_names or []), on_frame, ev)
            finally:
                self._abort = None

    def abort(self, reason: str = "abort requested") -> list[str]:
        """Abort the capture in progress (from any thread) and stop the devices at once
        (`emergency_stop`); also when no capture runs. Returns the devices' stop errors."""
        ev = self._abort
        if ev is not None:
            if isinstance(ev, Abort):
                ev.trip(reason)
            else:
                ev.set()
        return emergency_stop(self.trigger, self.turntable, self.lights, self.cameras)

    def _capture(self, out: Path, product, sku, seed, plan: CapturePlan, light_names: list[str],
                 on_frame: Callable[[Path, np.ndarray], None] | None = None,
                 ev: threading.Event | None = None) -> CaptureResult:
        t0 = time.monotonic()
        ev = ev if ev is not None else Abort()
        meta: dict = {
            "version": 1, "simulated": self.simulated, "product": {"id": product, "sku": sku}, "seed": seed,
            "started_at": _now_iso(), "finished_at": None,
            "status": "running", "error": None, "failed_device": None,
            "light_levels": None, "idle_levels": self._idle_levels(plan),
            "turntable_deg": [float(a) for a in plan.angles_deg],
            "trigger": {"mode": plan.trigger_mode, "pulse_us": plan.pulse_us, "channels": self._channels,
                        "delays_us": {}},
            "cameras": [{"index": self._indices[i], "id": c.camera_id, "trigger_channel": c.trigger_channel,
                         "exposure_us": None} for i, c in enumerate(self.cameras)],
            "devices": {}, "views": [], "warnings": [],
        }
        failure: DriverError | None = None
        where = "start"
        devices = (self.trigger, self.lights, self.turntable, *self.cameras)
        seen = [len(getattr(d, "warnings", []) or []) for d in devices]
        pending: list[str] = []          # views armed and not collected (yet)

        def check() -> None:
            if ev.is_set():
                raise DeviceAborted("rig", abort_reason(ev))

        try:
            where = "identifying the devices"
            check()
            for dev in (self.trigger, self.lights, self.turntable):
                meta["devices"][dev.kind] = asdict(dev.identity())
            for i, cam in enumerate(self.cameras):
                meta["cameras"][i]["exposure_us"] = cam.exposure_us
            st = self.lights.status()
            if st.faults and not st.open_channels and not any(f.startswith("over-temperature") for f in st.faults):
                meta["warnings"].append(f"{self.lights.name}: cleared a latched fault left from before")
                self.lights.clear_faults()
            where = "configuring the trigger box"
            check()
            self.trigger.set_enabled(self._channels)
            self.trigger.set_pulse(plan.pulse_us)
            for ch in self._channels:
                d = int(plan.channel_delays_us.get(ch, 0)) if plan.trigger_mode == "sequence" else 0
                self.trigger.set_delay(ch, d)
                meta["trigger"]["delays_us"][str(ch)] = d
            if plan.home:
                where = "homing the turntable"
                check()
                self.turntable.home(timeout=plan.home_timeout_s, cancel=ev)
            where = "switching the lights to the capture preset"
            check()
            levels = list(self.lights.set_levels(self._preset(plan)))
            meta["light_levels"] = [{"channel": c, "name": light_names[c] if c < len(light_names) else f"ch{c}",
                                     "level": v} for c, v in enumerate(levels)]
            ev.wait(plan.settle_s)
            check()
            self.lights.check()
            for p, angle in enumerate(plan.angles_deg):
                where = f"moving the turntable to {angle:.2f} deg (position {p})"
                check()
                pos = self.turntable.move_to(angle, timeout=plan.move_timeout_s, cancel=ev)
                shots = [Shot(view_name(i, p), i, p, float(angle)) for i in self._indices]
                where = f"arming the cameras at position {p}"
                check()
                for cam, shot in zip(self.cameras, shots):
                    cam.arm(shot)
                pending = [shot.view for shot in shots]
                where = f"checking the lights at position {p}"
                self.lights.check()
                where = f"firing at position {p}"
                report = self.trigger.fire(timeout=plan.fire_timeout_s, cancel=ev)
                where = f"collecting the images of position {p}"
                missing: list[CameraTimeout] = []
                for cam, shot in zip(self.cameras, shots):
                    if ev.is_set():            # no further frame: the exposed ones stay uncollected
                        break
                    try:
                        frame = cam.collect(timeout=plan.image_timeout_s)
                    except CameraTimeout as exc:
                        missing.append(exc)
                        continue
                    except DeviceAborted:
                        continue
                    rel = f"images/{shot.view}.png"
                    write_png(out / rel, frame.image)
                    pending.remove(shot.view)
                    if on_frame is not None:
                        try:
                            on_frame(out / rel, frame.image)
                        except Exception as exc:  # noqa: BLE001 - a consumer's failure loses no image
                            meta["warnings"].append(f"{rel} written, but not handed on: {exc}")
                            on_frame = None
                    meta["views"].append({
                        "name": shot.view, "image": rel, "camera": cam.camera_id, "camera_index": shot.camera_index,
                        "turntable_index": p, "turntable_deg": float(angle), "turntable_deg_measured": pos.deg,
                        "exposure_us": frame.exposure_us, "timestamp": frame.timestamp,
                        "fire_seq": report.seq, "height": int(frame.image.shape[0]),
                        "width": int(frame.image.shape[1]),
                    })
                check()
                pending = []
                if missing:
                    raise CaptureError(missing[0].device if len(missing) == 1 else ", ".join(m.device for m in missing),
                                       "; ".join(str(m) for m in missing), missing[0])
            where = "finishing the capture"
            check()
        except DriverError as exc:
            failure = exc
        finally:
            # an abort: requested (``ev``), or a device cut short by one (the trigger box's
            # hardware e-stop input ends a fire ABORTED before the station has noticed)
            aborted = failure is not None and (ev.is_set() or isinstance(failure, DeviceAborted))
            reason = abort_reason(ev) if ev.is_set() else str(failure)
            if aborted:
                # The abort's thread has stopped the devices already; a command of this thread
                # may have crossed its stop (a HOME, the lights preset): stop them once more.
                for err in emergency_stop(None, self.turntable, self.lights):
                    meta["warnings"].append(f"after the abort: {err}")
            else:
                try:
                    self.lights_idle()
                except DriverError as exc:
                    meta["warnings"].append(f"lights could not be set to idle: {exc}")
            if failure is not None and not aborted and where.startswith(("moving", "homing")):
                try:                     # leave the axis stopped, not still driving
                    self.turntable.stop()
                except DriverError as exc:
                    meta["warnings"].append(f"turntable could not be stopped: {exc}")
            for dev, n in zip(devices, seen):
                meta["warnings"].extend((getattr(dev, "warnings", []) or [])[n:])
            meta["finished_at"] = _now_iso()
            if aborted:
                meta["status"] = "aborted"
                meta["error"] = f"aborted while {where}: {reason}"
                meta["aborted"] = {"reason": reason, "while": where, "not_collected": pending,
                                   "device_error": None if failure.device == "rig" else str(failure)}
            elif failure is not None:
                meta["status"] = "failed"
                meta["failed_device"] = failure.device
                meta["error"] = f"{where}: {failure}"
            else:
                meta["status"] = "ok"
            (out / "capture.json").write_text(json.dumps(meta, indent=2, default=str))
        if failure is not None:
            saved = [v["name"] for v in meta["views"]]
            if aborted:
                raise CaptureAborted("rig", f"capture aborted while {where}: {reason} "
                                     f"({len(saved)} views saved in {out})", reason, failure, saved) from failure
            cause = failure.cause if isinstance(failure, CaptureError) and failure.cause else failure
            raise CaptureError(failure.device, f"capture failed while {where}: {failure.detail} "
                               f"({len(saved)} views saved in {out})", cause, saved) from failure
        return CaptureResult(out, meta["views"], [li["level"] for li in meta["light_levels"]], meta["warnings"],
                             time.monotonic() - t0)

    def close(self) -> None:
        self._cancel_idle()
        for dev in (self.trigger, self.lights, self.turntable, *self.cameras):
            try:
                dev.close()
            except DriverError:
                pass
