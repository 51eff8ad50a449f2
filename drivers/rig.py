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
``capture.json`` says ``status: "aborted"`` and keeps the views taken so far. `Abort` and
`emergency_stop` live in `drivers.estop` (re-exported here).
"""
from __future__ import annotations

import datetime as _dt
import json
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, NoReturn, Sequence

import numpy as np

from drivers.errors import CameraTimeout, CaptureAborted, CaptureError, ConfigError, DeviceAborted, DriverError
from drivers.estop import Abort, abort_reason, emergency_stop
from drivers.interfaces import (Camera, FireReport, Frame, LightController, Shot, TriggerBox, Turntable,
                                TurntablePosition)
from rigformat import RigDescription, write_rig


def view_name(camera_index: int, turntable_index: int) -> str:
    """``c<CC>_t<PP>`` (capture folder contract)."""
    return f"c{camera_index:02d}_t{turntable_index:02d}"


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


@dataclass
class _Run:
    """One capture in progress: what its steps share, and what its record says when it ends."""

    out: Path
    plan: CapturePlan
    ev: threading.Event
    meta: dict                       # capture.json as it stands
    light_names: list[str]
    on_frame: Callable[[Path, np.ndarray], None] | None
    where: str = "start"             # the step in progress, for the error and the record
    pending: list[str] = field(default_factory=list)   # views armed and not collected (yet)

    def check(self) -> None:
        """`DeviceAborted` once an abort was requested."""
        if self.ev.is_set():
            raise DeviceAborted("rig", abort_reason(self.ev))

    def enter(self, where: str) -> None:
        """Start step ``where``, unless an abort was requested."""
        self.where = where
        self.check()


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
        """The capture's steps in order, then its record in every case (`_wind_down`)."""
        t0 = time.monotonic()
        ev = ev if ev is not None else Abort()
        run = _Run(out, plan, ev, self._new_record(product, sku, seed, plan), light_names, on_frame)
        failure: DriverError | None = None
        devices = (self.trigger, self.lights, self.turntable, *self.cameras)
        seen = [len(getattr(d, "warnings", []) or []) for d in devices]
        try:
            self._identify(run)
            self._configure_trigger(run)
            if plan.home:
                run.enter("homing the turntable")
                self.turntable.home(timeout=plan.home_timeout_s, cancel=ev)
            self._lights_to_preset(run)
            for p, angle in enumerate(plan.angles_deg):
                self._take_position(run, p, angle)
            run.enter("finishing the capture")
        except DriverError as exc:
            failure = exc
        finally:
            aborted, reason = self._wind_down(run, failure, devices, seen)
        if failure is not None:
            self._raise_failure(run, failure, aborted, reason)
        meta = run.meta
        return CaptureResult(out, meta["views"], [li["level"] for li in meta["light_levels"]], meta["warnings"],
                             time.monotonic() - t0)

    def _new_record(self, product, sku, seed, plan: CapturePlan) -> dict:
        """capture.json as it stands when the capture starts (``status: "running"``)."""
        return {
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

    def _identify(self, run: _Run) -> None:
        """Record every device's identity and the cameras' exposures; clear a light fault
        latched before the capture (not an open channel, not over-temperature)."""
        run.enter("identifying the devices")
        meta = run.meta
        for dev in (self.trigger, self.lights, self.turntable):
            meta["devices"][dev.kind] = asdict(dev.identity())
        for i, cam in enumerate(self.cameras):
            meta["cameras"][i]["exposure_us"] = cam.exposure_us
        st = self.lights.status()
        if st.faults and not st.open_channels and not any(f.startswith("over-temperature") for f in st.faults):
            meta["warnings"].append(f"{self.lights.name}: cleared a latched fault left from before")
            self.lights.clear_faults()

    def _configure_trigger(self, run: _Run) -> None:
        """Enable the cameras' channels, set the pulse width and each channel's delay (0
        unless the plan fires in sequence)."""
        run.enter("configuring the trigger box")
        plan = run.plan
        self.trigger.set_enabled(self._channels)
        self.trigger.set_pulse(plan.pulse_us)
        for ch in self._channels:
            d = int(plan.channel_delays_us.get(ch, 0)) if plan.trigger_mode == "sequence" else 0
            self.trigger.set_delay(ch, d)
            run.meta["trigger"]["delays_us"][str(ch)] = d

    def _lights_to_preset(self, run: _Run) -> None:
        """Lights to the capture preset (recorded with the channels' names), then wait for
        them to settle and check them."""
        run.enter("switching the lights to the capture preset")
        names = run.light_names
        levels = list(self.lights.set_levels(self._preset(run.plan)))
        run.meta["light_levels"] = [{"channel": c, "name": names[c] if c < len(names) else f"ch{c}",
                                     "level": v} for c, v in enumerate(levels)]
        run.ev.wait(run.plan.settle_s)
        run.check()
        self.lights.check()

    def _take_position(self, run: _Run, p: int, angle: float) -> None:
        """One turntable position: move, arm every camera, check the lights, fire, collect;
        `CaptureError` naming the cameras whose images did not arrive."""
        plan = run.plan
        run.enter(f"moving the turntable to {angle:.2f} deg (position {p})")
        pos = self.turntable.move_to(angle, timeout=plan.move_timeout_s, cancel=run.ev)
        shots = [Shot(view_name(i, p), i, p, float(angle)) for i in self._indices]
        run.enter(f"arming the cameras at position {p}")
        for cam, shot in zip(self.cameras, shots):
            cam.arm(shot)
        run.pending = [shot.view for shot in shots]
        run.where = f"checking the lights at position {p}"
        self.lights.check()
        run.where = f"firing at position {p}"
        report = self.trigger.fire(timeout=plan.fire_timeout_s, cancel=run.ev)
        run.where = f"collecting the images of position {p}"
        missing = self._collect(run, p, angle, shots, pos, report)
        run.check()
        run.pending = []
        if missing:
            raise CaptureError(missing[0].device if len(missing) == 1 else ", ".join(m.device for m in missing),
                               "; ".join(str(m) for m in missing), missing[0])

    def _collect(self, run: _Run, p: int, angle: float, shots: list[Shot], pos: TurntablePosition,
                 report: FireReport) -> list[CameraTimeout]:
        """Collect and keep one image per camera of a position; returns the cameras' timeouts.
        Once an abort is requested no further frame is taken (the exposed ones stay uncollected)."""
        missing: list[CameraTimeout] = []
        for cam, shot in zip(self.cameras, shots):
            if run.ev.is_set():
                break
            try:
                frame = cam.collect(timeout=run.plan.image_timeout_s)
            except CameraTimeout as exc:
                missing.append(exc)
                continue
            except DeviceAborted:
                continue
            self._keep_frame(run, cam, shot, frame, p, angle, pos, report)
        return missing

    def _keep_frame(self, run: _Run, cam: Camera, shot: Shot, frame: Frame, p: int, angle: float,
                    pos: TurntablePosition, report: FireReport) -> None:
        """Write one image, hand it on (`on_frame`: a failure is a warning, and it is handed
        nothing more) and record its view."""
        rel = f"images/{shot.view}.png"
        write_png(run.out / rel, frame.image)
        run.pending.remove(shot.view)
        if run.on_frame is not None:
            try:
                run.on_frame(run.out / rel, frame.image)
            except Exception as exc:  # noqa: BLE001 - a consumer's failure loses no image
                run.meta["warnings"].append(f"{rel} written, but not handed on: {exc}")
                run.on_frame = None
        run.meta["views"].append({
            "name": shot.view, "image": rel, "camera": cam.camera_id, "camera_index": shot.camera_index,
            "turntable_index": p, "turntable_deg": float(angle), "turntable_deg_measured": pos.deg,
            "exposure_us": frame.exposure_us, "timestamp": frame.timestamp,
            "fire_seq": report.seq, "height": int(frame.image.shape[0]),
            "width": int(frame.image.shape[1]),
        })

    def _wind_down(self, run: _Run, failure: DriverError | None, devices: Sequence,
                   seen: list[int]) -> tuple[bool, str]:
        """After the steps, whatever happened: leave the devices safe, gather their warnings,
        write capture.json with the outcome. Returns (aborted, the abort's reason or the error)."""
        ev, meta, where = run.ev, run.meta, run.where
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
            meta["aborted"] = {"reason": reason, "while": where, "not_collected": run.pending,
                               "device_error": None if failure.device == "rig" else str(failure)}
        elif failure is not None:
            meta["status"] = "failed"
            meta["failed_device"] = failure.device
            meta["error"] = f"{where}: {failure}"
        else:
            meta["status"] = "ok"
        (run.out / "capture.json").write_text(json.dumps(meta, indent=2, default=str))
        return aborted, reason

    def _raise_failure(self, run: _Run, failure: DriverError, aborted: bool, reason: str) -> NoReturn:
        """`CaptureAborted` or `CaptureError` for a capture that did not end ok, naming the
        step and the views saved."""
        out, where = run.out, run.where
        saved = [v["name"] for v in run.meta["views"]]
        if aborted:
            raise CaptureAborted("rig", f"capture aborted while {where}: {reason} "
                                 f"({len(saved)} views saved in {out})", reason, failure, saved) from failure
        cause = failure.cause if isinstance(failure, CaptureError) and failure.cause else failure
        raise CaptureError(failure.device, f"capture failed while {where}: {failure.detail} "
                           f"({len(saved)} views saved in {out})", cause, saved) from failure

    def close(self) -> None:
        self._cancel_idle()
        for dev in (self.trigger, self.lights, self.turntable, *self.cameras):
            try:
                dev.close()
            except DriverError:
                pass
