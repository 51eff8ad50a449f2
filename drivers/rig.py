"""The rig: owns the devices and runs one capture (paper, section 3.2).

Sequence: home the turntable, lights to the capture preset, wait for settle, then for each
turntable position: move and wait until in position, arm every camera, fire (all channels
together or in a programmed sequence), collect one image per camera with a timeout. The
lights go back to idle at the end and on any error, and also when the rig has been idle
for ``idle_after_s``. Every image is written to ``images/<view>.png`` as soon as it arrives
and ``capture.json`` is written in every case (``status`` ok / failed, with the error), so
nothing already captured is lost.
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

from drivers.errors import CameraTimeout, CaptureError, ConfigError, DriverError
from drivers.interfaces import Camera, LightController, Shot, TriggerBox, Turntable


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


class Rig:
    """The trigger box, light controller, turntable and cameras of one station.

    ``cameras[i]`` is camera index ``i`` (view names ``c<ii>_t<pp>``); each camera fires on
    its ``trigger_channel`` (default: its index modulo the trigger box's channel count; one
    channel may drive several cameras).
    """

    def __init__(self, trigger: TriggerBox, lights: LightController, turntable: Turntable,
                 cameras: Sequence[Camera], plan: CapturePlan | None = None, idle_after_s: float = 120.0):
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
                plan: CapturePlan | None = None, rig_json: dict | None = None, sku: str | None = None,
                light_names: Sequence[str] | None = None,
                on_frame: Callable[[Path, np.ndarray], None] | None = None) -> CaptureResult:
        """Run one capture into ``out_dir`` (``images/``, ``capture.json``, and ``rig.json`` if given).

        ``light_names`` name the light channels in capture.json (default: from ``rig_json``'s
        ``lights``, else ``ch<n>``). ``on_frame(path, rgb)`` is called with every image once it
        is written (the station keeps the decoded frames for the stages after the capture); an
        error it raises is a warning in capture.json, never a failed capture. Raises
        `CaptureError` (``device`` = the failing device, ``captured`` = views saved).
        """
        plan = plan or self.plan
        plan.validate()
        out = Path(out_dir)
        (out / "images").mkdir(parents=True, exist_ok=True)
        if rig_json is not None:
            (out / "rig.json").write_text(json.dumps(rig_json, indent=2))
        if light_names is None and rig_json is not None:
            light_names = {int(li["channel"]): li.get("name", f"ch{li['channel']}")
                           for li in rig_json.get("lights", [])}
            light_names = [light_names.get(c, f"ch{c}") for c in range(self.lights.channels)]
        with self._lock:
            self._cancel_idle()
            return self._capture(out, product, sku, seed, plan, list(light_names or []), on_frame)

    def _capture(self, out: Path, product, sku, seed, plan: CapturePlan, light_names: list[str],
                 on_frame: Callable[[Path, np.ndarray], None] | None = None) -> CaptureResult:
        t0 = time.monotonic()
        meta: dict = {
            "version": 1, "simulated": False, "product": {"id": product, "sku": sku}, "seed": seed,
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
        try:
            where = "identifying the devices"
            for dev in (self.trigger, self.lights, self.turntable):
                meta["devices"][dev.kind] = asdict(dev.identity())
            for i, cam in enumerate(self.cameras):
                meta["cameras"][i]["exposure_us"] = cam.exposure_us
            st = self.lights.status()
            if st.faults and not st.open_channels and not any(f.startswith("over-temperature") for f in st.faults):
                meta["warnings"].append(f"{self.lights.name}: cleared a latched fault left from before")
                self.lights.clear_faults()
            where = "configuring the trigger box"
            self.trigger.set_enabled(self._channels)
            self.trigger.set_pulse(plan.pulse_us)
            for ch in self._channels:
                d = int(plan.channel_delays_us.get(ch, 0)) if plan.trigger_mode == "sequence" else 0
                self.trigger.set_delay(ch, d)
                meta["trigger"]["delays_us"][str(ch)] = d
            if plan.home:
                where = "homing the turntable"
                self.turntable.home(timeout=plan.home_timeout_s)
            where = "switching the lights to the capture preset"
            levels = list(self.lights.set_levels(self._preset(plan)))
            meta["light_levels"] = [{"channel": c, "name": light_names[c] if c < len(light_names) else f"ch{c}",
                                     "level": v} for c, v in enumerate(levels)]
            time.sleep(plan.settle_s)
            self.lights.check()
            for p, angle in enumerate(plan.angles_deg):
                where = f"moving the turntable to {angle:.2f} deg (position {p})"
                pos = self.turntable.move_to(angle, timeout=plan.move_timeout_s)
                shots = [Shot(view_name(i, p), i, p, float(angle)) for i in self._indices]
                where = f"arming the cameras at position {p}"
                for cam, shot in zip(self.cameras, shots):
                    cam.arm(shot)
                where = f"checking the lights at position {p}"
                self.lights.check()
                where = f"firing at position {p}"
                report = self.trigger.fire(timeout=plan.fire_timeout_s)
                where = f"collecting the images of position {p}"
                missing: list[CameraTimeout] = []
                for cam, shot in zip(self.cameras, shots):
                    try:
                        frame = cam.collect(timeout=plan.image_timeout_s)
                    except CameraTimeout as exc:
                        missing.append(exc)
                        continue
                    rel = f"images/{shot.view}.png"
                    write_png(out / rel, frame.image)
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
                if missing:
                    raise CaptureError(missing[0].device if len(missing) == 1 else ", ".join(m.device for m in missing),
                                       "; ".join(str(m) for m in missing), missing[0])
        except DriverError as exc:
            failure = exc
        finally:
            try:
                self.lights_idle()
            except DriverError as exc:
                meta["warnings"].append(f"lights could not be set to idle: {exc}")
            if failure is not None and where.startswith(("moving", "homing")):
                try:                     # leave the axis stopped, not still driving
                    self.turntable.stop()
                except DriverError as exc:
                    meta["warnings"].append(f"turntable could not be stopped: {exc}")
            for dev, n in zip(devices, seen):
                meta["warnings"].extend((getattr(dev, "warnings", []) or [])[n:])
            meta["finished_at"] = _now_iso()
            if failure is not None:
                meta["status"] = "failed"
                meta["failed_device"] = failure.device
                meta["error"] = f"{where}: {failure}"
            else:
                meta["status"] = "ok"
            (out / "capture.json").write_text(json.dumps(meta, indent=2, default=str))
        if failure is not None:
            saved = [v["name"] for v in meta["views"]]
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
