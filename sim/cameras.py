"""Simulated camera backend: renders through the simulated rig when the trigger fires.

A `SimCamera` listens to an emulated trigger box (`sim.devices.triggerbox.TriggerBoxModel`,
whichever transport serves it). When its channel fires while armed, it takes the exposure's
conditions at that instant, the emulated lights' current output and the emulated
turntable's angle, and `collect` renders that view (``SimScene.render_view``) with the
per-view noise seed `sim.render.view_noise_seed(capture_seed, camera_index, turntable_index)`
that ``station sim capture`` uses too, so both give identical images for the same seed.
"""
from __future__ import annotations

import threading
from pathlib import Path

from drivers.errors import CameraTimeout
from drivers.interfaces import Camera, Frame, Identity, Shot
from drivers.rig import CapturePlan, Rig
from sim.degrade import exposure_gain

#: Nominal exposure of the simulated cameras, microseconds (the same as ``sim.capture.EXPOSURE_US``).
NOMINAL_EXPOSURE_US = 8000


class SimCamera(Camera):
    """A camera of the simulated rig.

    Parameters
    ----------
    scene : sim.render.SimScene (anything with ``render_view(camera_id, deg, levels, noise_seed)``)
    camera_id, camera_index : the rig camera (``c03``) and its index (3).
    capture_seed : seed of the capture (noise seeds derive from it).
    trigger : TriggerBoxModel the camera's trigger input is wired to.
    lights : LightModel (``levels()``) or None (all channels at 1.0).
    turntable : TurntableModel (``position_deg()``) or None (the shot's commanded angle).
    exposure_us : nominal exposure (scaled per view by the scene's exposure variation).
    noise_seed_fn : (capture_seed, camera_index, turntable_index) -> int; default
        `sim.render.view_noise_seed`.
    """

    def __init__(self, scene, camera_id: str, camera_index: int, capture_seed: int, trigger,
                 lights=None, turntable=None, trigger_channel: int | None = None, exposure_us: int = NOMINAL_EXPOSURE_US,
                 name: str | None = None, noise_seed_fn=None):
        super().__init__(camera_id, camera_index % trigger.channels if trigger_channel is None else trigger_channel,
                         name or f"simulated camera {camera_id}")
        self.scene = scene
        self.camera_index = int(camera_index)
        self.capture_seed = int(capture_seed)
        self.trigger_model = trigger
        self.lights_model = lights
        self.turntable_model = turntable
        self._exposure = int(exposure_us)
        self.noise_seed_fn = noise_seed_fn   # default: sim.render.view_noise_seed
        self.deliver = True            # knob: False = the camera never delivers an image
        self._exposed = threading.Event()
        self._conditions: tuple | None = None
        self._armed = False
        trigger.add_fire_listener(self._on_fire)

    def _on_fire(self, channel: int, seq: int, t: float) -> None:
        if channel != self.trigger_channel or not self._armed:
            return
        levels = tuple(self.lights_model.levels()) if self.lights_model is not None else None
        deg = self.turntable_model.position_deg() if self.turntable_model is not None else None
        self._conditions = (deg, levels, seq, t)
        self._armed = False
        self._exposed.set()

    def _do_identity(self) -> Identity:
        return Identity(self.kind, "simulated rig camera", self.camera_id, "-", f"sim://camera/{self.camera_id}")

    def _do_arm(self, shot: Shot) -> None:
        self._conditions = None
        self._exposed.clear()
        self._armed = True

    def _do_collect(self, shot: Shot, timeout: float) -> Frame:
        if not self.deliver or not self._exposed.wait(timeout):
            self._armed = False
            raise CameraTimeout(self.name, f"no image within {timeout:.3g} s of view {shot.view} "
                                f"(trigger channel {self.trigger_channel})")
        deg, levels, seq, t = self._conditions
        if deg is None:
            deg = shot.turntable_deg
        fn = self.noise_seed_fn
        if fn is None:
            # here, not at the top: sim.render loads pyrender and OpenGL, which a camera over
            # another scene (anything with render_view) never needs
            from sim.render import view_noise_seed as fn
        seed = fn(self.capture_seed, self.camera_index, shot.turntable_index)
        img = self.scene.render_view(self.camera_id, float(deg), levels, seed)
        return Frame(img, t, self._view_exposure(seed), f"render of {self.camera_id} at {deg:.2f} deg, fire {seq}")

    def _view_exposure(self, noise_seed: int) -> float:
        """The exposure of this view: nominal, scaled by the scene's exposure variation."""
        deg = getattr(self.scene, "degradations", None)
        if deg is None:
            return self._exposure
        return round(self._exposure * exposure_gain(deg, noise_seed), 3)

    def _do_get_exposure(self) -> int | None:
        return self._exposure

    def _do_set_exposure(self, us: int) -> None:
        self._exposure = us

    def _do_close(self) -> None:
        self.trigger_model.remove_fire_listener(self._on_fire)


def capture_through_devices(out_dir, scene, *, line: str = "pty", lights: str = "tcp",
                            light_levels=None, product_id: str | None = None, truth: bool = False,
                            timeout: float = 0.5, image_timeout_s: float = 30.0):
    """One capture of ``scene`` through the real drivers and the emulated devices.

    Starts the emulated trigger box and turntable (``line``: pty or tcp) and light controller
    (``lights``: Modbus tcp or rtu), wires a `SimCamera` per rig camera (less the scene's
    missing cameras) to them, runs `drivers.Rig.capture` into ``out_dir`` and writes the
    calibration (``rig.json``, ``colmap/``) and, with ``truth``, ``truth/`` as
    `sim.capture.simulate_capture` does. Returns the `drivers.CaptureResult`.
    """
    # here, not at the top: sim.capture loads the renderer (pyrender, OpenGL) and
    # sim.devices.rig the emulated devices' servers (pymodbus), which SimCamera never needs
    from sim.capture import capture_views, write_calibration, write_truth
    from sim.devices.rig import EmulatedRig

    rig = scene.rig
    views = capture_views(scene)
    present = {v.camera for v in views}
    out = Path(out_dir)
    with EmulatedRig(line=line, lights=lights, light_channels=len(rig.lights),
                     speed_deg_s=3600.0, accel_deg_s2=36000.0) as emu:
        trig, lc, turn = emu.drivers(timeout=timeout)
        cams = [SimCamera(scene, c.id, i, scene.seed, emu.trigger_model, emu.light_model, emu.turntable_model)
                for i, c in enumerate(rig.cameras) if c.id in present]
        plan = CapturePlan(angles_deg=list(rig.turntable_deg), light_levels=scene.light_levels(light_levels),
                           settle_s=0.0, image_timeout_s=image_timeout_s, move_timeout_s=10, home_timeout_s=10)
        station = Rig(trig, lc, turn, cams, plan, idle_after_s=0)
        try:
            result = station.capture(out, product=product_id or scene.product.name, seed=scene.seed,
                                     light_names=[li.name for li in rig.lights])
        finally:
            station.close()
    write_calibration(out, rig, views)
    if truth:
        write_truth(out, scene, views)
    return result
