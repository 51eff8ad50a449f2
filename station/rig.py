"""The station's rig: the real devices of ``[rig]`` or, with none configured, the simulated rig.

Both run captures through `drivers.Rig` with the real drivers. The simulated rig starts the
emulated trigger box, turntable (ptys) and light controller (Modbus TCP) once and keeps
them, and wires simulated cameras (`sim.cameras.SimCamera`) for each capture to a scene of
the product on the plate; the real rig opens the configured devices and writes the
calibration of ``settings.calibration`` as the capture's ``rig.json``.

One process owns the rig (the capture worker); it reports the devices' health to the
database and stops the rig when the e-stop is engaged: `RigBackend.abort` aborts the capture
in progress and at once sends ``ABORT`` to the trigger box and the turntable (which then
needs homing; every capture homes it first) and switches the lights off. The trigger box's
hardware e-stop input (`RigBackend.estop_input`) is polled by the worker, which engages the
station's e-stop when it is asserted.
"""
from __future__ import annotations

import json
import shutil
import threading
import zlib
from dataclasses import asdict
from pathlib import Path
from typing import Any

from drivers.errors import CaptureError, DriverError
from drivers.rig import Abort, emergency_stop
from rigformat import read_rig

_backend_lock = threading.Lock()
_backend: "RigBackend | None" = None


def _device_report(name: str, dev) -> dict[str, Any]:
    try:
        ident = asdict(dev.identity())
        state = dev.state()
        return {"name": name, "kind": dev.kind, "ok": True, "identity": ident, "state": state, "error": None}
    except DriverError as exc:
        return {"name": name, "kind": getattr(dev, "kind", ""), "ok": False, "identity": {}, "state": {},
                "error": str(exc)}


def keep_frame(path: Path, rgb) -> None:
    """Keep a frame just written to ``path`` decoded for the stages after the capture
    (`pipeline.reconstruct.capture.FRAMES`)."""
    from pipeline.reconstruct.capture import FRAMES

    FRAMES.put(path, rgb)


class RigBackend:
    simulated = False
    keep_frames = True
    """Hand every frame to the process's image cache (`pipeline.reconstruct.capture.FRAMES`), so
    that the stages after the capture do not decode the images again; off in a process that
    only captures (worker role ``capture``)."""

    _pending_abort: Abort | None = None
    _current_abort: Abort | None = None

    def _on_frame(self):
        return keep_frame if self.keep_frames else None

    def capture(self, out_dir: Path, sku: str, job_id: int) -> Any:
        raise NotImplementedError

    # ---------------------------------------------------------------- e-stop
    def arm_abort(self) -> Abort:
        """A fresh abort for the next capture: the worker takes it before it starts watching
        the e-stop, so that an e-stop engaged before the capture begins still aborts it."""
        self._pending_abort = ab = Abort()
        return ab

    def _take_abort(self) -> Abort:
        ab, self._pending_abort = self._pending_abort or Abort(), None
        self._current_abort = ab
        return ab

    def abort(self, reason: str) -> list[str]:
        """The e-stop, from any thread: abort the capture in progress (or the one about to
        start) and stop the devices now (`drivers.rig.emergency_stop`). Returns the errors of
        the devices that could not be stopped."""
        for ab in (self._pending_abort, self._current_abort):
            if ab is not None:
                ab.trip(reason)
        return emergency_stop(*self._stoppable())

    def _stoppable(self) -> tuple:
        """(trigger box, turntable, lights, cameras) to stop."""
        raise NotImplementedError

    def estop_input(self) -> dict:
        """The trigger box's hardware e-stop input, ``{"asserted": bool, "count": int}``."""
        return self._stoppable()[0].estop_input()

    def health(self) -> list[dict[str, Any]]:
        raise NotImplementedError

    def lights_off(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        pass


class SimRigBackend(RigBackend):
    """The simulated rig: emulated devices behind the real drivers, rendered cameras."""

    simulated = True

    def __init__(self, settings):
        from sim.devices.rig import EmulatedRig
        from sim.rig import rig_preset

        s = settings.sim
        self.settings = settings
        self.rig = rig_preset(s.preset, s.width, s.height, s.turntable_deg)
        self.emulated = EmulatedRig(line="pty", lights="tcp", light_channels=len(self.rig.lights),
                                    speed_deg_s=3600.0, accel_deg_s2=36000.0)
        self.trigger, self.lights, self.turntable = self.emulated.drivers(timeout=s.timeout_s)
        self.camera_faults: set[str] = set()   # camera ids that deliver no image (fault injection)
        self._cams: list = []                  # the cameras of the capture in progress

    def _product(self, sku: str):
        import numpy as np

        from sim.capture import resolve_product
        from sim.products import random_product

        if self.settings.sim.product:
            return resolve_product(self.settings.sim.product, 0)
        return random_product(np.random.default_rng([zlib.crc32(sku.encode()), 10]))

    def capture(self, out_dir: Path, sku: str, job_id: int):
        from drivers.rig import CapturePlan, Rig
        from sim.cameras import SimCamera
        from sim.capture import capture_views, write_background, write_calibration, write_truth
        from sim.render import build_scene

        seed = zlib.crc32(f"{sku}#{job_id}".encode()) & 0x7FFFFFFF
        scene = build_scene(self._product(sku), self.rig, seed)
        views = capture_views(scene)
        present = {v.camera for v in views}
        emu = self.emulated
        cams = [SimCamera(scene, c.id, i, seed, emu.trigger_model, emu.light_model, emu.turntable_model)
                for i, c in enumerate(self.rig.cameras) if c.id in present]
        for cam in cams:
            cam.deliver = cam.camera_id not in self.camera_faults
        plan = CapturePlan(angles_deg=list(self.rig.turntable_deg), light_levels=scene.light_levels(None),
                           settle_s=0.0, image_timeout_s=self.settings.sim.image_timeout_s, move_timeout_s=10, home_timeout_s=10)
        rig = Rig(self.trigger, self.lights, self.turntable, cams, plan, idle_after_s=0, simulated=True)
        abort = self._take_abort()
        self._cams = cams
        try:
            result = rig.capture(out_dir, product=scene.product.name, seed=seed, sku=sku,
                                 light_names=[li.name for li in self.rig.lights], on_frame=self._on_frame(),
                                 abort=abort)
        finally:
            self._cams = []
            rig._cancel_idle()
            for cam in cams:
                cam.close()
        write_calibration(Path(out_dir), self.rig, views)
        write_background(Path(out_dir), scene, views, plan.light_levels)
        if self.settings.sim.truth:
            write_truth(Path(out_dir), scene, views, depth=False)
        return result

    def health(self) -> list[dict[str, Any]]:
        out = [_device_report("trigger box", self.trigger), _device_report("light controller", self.lights),
               _device_report("turntable", self.turntable)]
        for c in self.rig.cameras:
            fault = c.id in self.camera_faults
            out.append({"name": f"camera {c.id}", "kind": "camera", "ok": not fault,
                        "identity": {"model": "simulated rig camera", "serial": c.id, "address": f"sim://camera/{c.id}"},
                        "state": {"ring": c.ring, "width": c.width, "height": c.height},
                        "error": "delivers no image" if fault else None})
        return out

    def lights_off(self) -> None:
        self.lights.idle()

    def _stoppable(self) -> tuple:
        return self.trigger, self.turntable, self.lights, list(self._cams)

    def close(self) -> None:
        for d in (self.trigger, self.lights, self.turntable):
            try:
                d.close()
            except DriverError:
                pass
        self.emulated.close()


def copy_background(src: Path, out_dir: Path) -> int:
    """Copy the empty rig's images that `station rig calibrate` keeps beside rig.json into a
    capture (``background/``, one per view name the capture has); returns how many. The
    segmentation differences every image against them; without them it models the
    background from the other views."""
    import shutil

    from pipeline.reconstruct.capture import BACKGROUND_DIR

    if not src.is_dir():
        return 0
    names = {p.name for p in (out_dir / "images").glob("*.png")}
    dst = out_dir / BACKGROUND_DIR
    n = 0
    for p in src.glob("*.png"):
        if p.name in names:
            dst.mkdir(exist_ok=True)
            shutil.copyfile(p, dst / p.name)
            n += 1
    return n


class RealRigBackend(RigBackend):
    """The devices named in ``[rig]``, with the calibration of ``settings.calibration``."""

    def __init__(self, settings):
        from drivers.config import rig_from_config
        from drivers.rig import CapturePlan

        self.settings = settings
        self.calibration = read_rig(settings.calibration)
        angles = settings.capture_angles_deg or self.calibration.turntable.angles_deg or [0.0]
        self.plan = CapturePlan(angles_deg=[float(a) for a in angles])
        self.rig = rig_from_config(settings.rig, self.plan)

    def capture(self, out_dir: Path, sku: str, job_id: int):
        result = self.rig.capture(out_dir, product=sku, sku=sku, calibration=self.calibration,
                                  on_frame=self._on_frame(), abort=self._take_abort())
        from pipeline.reconstruct.capture import BACKGROUND_DIR

        copy_background(Path(self.settings.calibration).parent / BACKGROUND_DIR, Path(out_dir))
        return result

    def health(self) -> list[dict[str, Any]]:
        r = self.rig
        out = [_device_report("trigger box", r.trigger), _device_report("light controller", r.lights),
               _device_report("turntable", r.turntable)]
        out += [_device_report(f"camera {c.camera_id}", c) for c in r.cameras]
        return out

    def lights_off(self) -> None:
        self.rig.lights_idle()

    def _stoppable(self) -> tuple:
        r = self.rig
        return r.trigger, r.turntable, r.lights, list(r.cameras)

    def close(self) -> None:
        self.rig.close()


def backend(settings) -> RigBackend:
    """The rig of this process (opened on first use)."""
    global _backend
    with _backend_lock:
        if _backend is None:
            _backend = SimRigBackend(settings) if settings.simulated else RealRigBackend(settings)
        return _backend


def close_backend() -> None:
    global _backend
    with _backend_lock:
        if _backend is not None:
            _backend.close()
            _backend = None


def capture_job(job_dir: Path, settings) -> None:
    """The capture stage: the rig captures into ``job_dir/capture`` (atomically).

    A failed or aborted capture keeps what it saved in ``job_dir/capture-failed-<n>`` (its
    capture.json says ``status`` ``failed`` or ``aborted``) and raises the
    `drivers.CaptureError` naming the device (`drivers.CaptureAborted` for an abort), with
    ``kept`` = that folder. ``capture/`` is not written: a retry captures again.
    """
    from pipeline.stage import open_stage

    job_dir = Path(job_dir)
    meta = _read_meta(job_dir)
    sku, job_id = str(meta.get("sku", job_dir.name)), int(meta.get("id", 0))
    rig = backend(settings)
    with open_stage(job_dir, "capture", inputs={"sku": sku, "simulated": rig.simulated}, config=None) as st:
        try:
            res = rig.capture(st.dir, sku, job_id)
        except CaptureError as exc:
            n = 1 + sum(1 for _ in job_dir.glob("capture-failed-*"))
            shutil.copytree(st.dir, job_dir / f"capture-failed-{n}")
            exc.kept = job_dir / f"capture-failed-{n}"
            raise
        st.results.update({"views": len(res.views), "duration_s": round(res.duration_s, 3)})
        st.warnings.extend(res.warnings)
        st.outputs.update({"images": "images", "rig": "rig.json", "capture": "capture.json"})


def _read_meta(job_dir: Path) -> dict[str, Any]:
    try:
        return json.loads((job_dir / "job.json").read_text())
    except (OSError, ValueError):
        return {}

