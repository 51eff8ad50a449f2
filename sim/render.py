"""Headless rendering of the simulated rig with pyrender (EGL through Mesa by default).

:class:`SimScene` holds one product placed on the plate of one rig, with its materials, the
plate and its printed targets, the cyclorama and the lights. :meth:`SimScene.render_view` gives
the image one camera delivers at one turntable angle under given light levels;
:meth:`SimScene.render_truth` the product's mask and depth for the same view, rendered with a
single sample at pixel centres (the colour pass is multisampled like a real lens and sensor
blur edges, but a truth mask taken from multisampled depth would be shifted by a fraction of a
pixel).

The product is rendered by pyrender into the image region that can hold it; the plate (a
flat matte plane under everything) is warped into the view through its homography and the
product composited over it (see :class:`PlateImage`).

One OpenGL context and renderer is kept for the whole process (creating one is slow), with
framebuffers for the few region sizes rendered (:mod:`sim.gl_context`);
:func:`release_renderers` frees it. The plate's texture and its warp into a view are in
:mod:`sim.plate_image`.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

# sim.gl_context first: it selects the EGL platform (and patches numpy) before pyrender loads
from sim.gl_context import ContextLost, render_lock, render_scene, release_renderers, shared_context  # noqa: F401
from sim.gl_context import OrderedScene

import pyrender

from sim.degrade import Degradations, apply_sensor, pose_offset, validate_cameras
from sim.errors import RenderError, RigError
from sim.plate_image import PLATE_TEXTURE_PX, PlateImage, plate_key, plate_texture  # noqa: F401
from sim.products import Appearance, Product, make_appearance, texture_layout
from sim.rig import ARUCO_CELLS, MAX_OFFSET_MM, Camera, Plate, Rig, random_placement, rotz  # noqa: F401

ZNEAR_MM = 20.0
ZFAR_MM = 8000.0
#: Mask holes smaller than this fraction of the mask are filled (scan slits); larger ones are
#: real openings (a handle) and stay.
HOLE_FILL_FRACTION = 0.02

_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def view_noise_seed(capture_seed: int, camera_index: int, turntable_index: int) -> int:
    """The sensor-noise seed of one view of a capture: the same for ``station sim capture``
    and for captures through the emulated devices, so both give byte-identical images."""
    ss = np.random.SeedSequence([int(capture_seed) & 0xFFFFFFFF, int(camera_index), int(turntable_index), 0x5E1D])
    return int(ss.generate_state(1, np.uint32)[0])


def background_noise_seed(camera_index: int, turntable_index: int) -> int:
    """The sensor-noise seed of one view of the empty rig written beside a capture: its own
    noise (the background was taken at another time than the capture), and the same for every
    capture of the rig, as a real rig's captures all carry the images of its one calibration."""
    ss = np.random.SeedSequence([int(camera_index), int(turntable_index), 0xBAC6])
    return int(ss.generate_state(1, np.uint32)[0])


# ---------------------------------------------------------------- scene parts


#: The plate images of the last rigs rendered, by plate and texture size.
_plates: dict[tuple, PlateImage] = {}


def _product_mesh(product: Product, appearance: Appearance, pose: np.ndarray) -> tuple[pyrender.Mesh, bool]:
    """The product's pyrender mesh in the rig frame, and whether its back faces may be culled
    (a closed, consistently wound surface, then oriented outward): culling halves the shading
    work; open scans are drawn two-sided."""
    mesh = product.mesh.copy()
    mesh.apply_transform(pose)
    cull = bool(mesh.is_watertight and mesh.is_winding_consistent)
    if cull and mesh.volume < 0:
        mesh.invert()
    parts = texture_layout(mesh)
    prims = []
    for part, geo in parts.items():
        image = appearance.side if part == "side" else appearance.cap
        kwargs = dict(metallicFactor=appearance.metallic, roughnessFactor=appearance.roughness,
                      baseColorFactor=[*appearance.base_colour, 1.0])
        if image is not None:
            kwargs["baseColorTexture"] = pyrender.Texture(source=image, source_channels="RGB")
        prims.append(pyrender.Primitive(positions=geo["positions"], normals=geo["normals"],
                                        texcoord_0=geo["uv"] if image is not None else None,
                                        material=pyrender.MetallicRoughnessMaterial(**kwargs)))
    return pyrender.Mesh(primitives=prims, name="product"), cull

# ---------------------------------------------------------------- the scene


def placement_pose(yaw_deg: float, dx: float, dy: float) -> np.ndarray:
    """(4, 4) product-frame -> rig-frame transform ``translate(dx, dy, 0) @ Rz(yaw)``."""
    T = np.eye(4)
    T[:3, :3] = rotz(yaw_deg)
    T[:3, 3] = [dx, dy, 0.0]
    return T



def check_light_levels(rig: Rig, light_levels: Sequence[float] | None) -> list[float]:
    """``light_levels`` as floats, one 0..1 level per light channel of ``rig`` (``None``: all
    fully on); :class:`RigError` naming the channels otherwise."""
    n = len(rig.lights)
    if light_levels is None:
        return [1.0] * n
    levels = [float(x) for x in light_levels]
    if len(levels) != n:
        raise RigError(f"light_levels: expected {n} levels (channels "
                       f"{', '.join(f'{li.channel}:{li.name}' for li in rig.lights)}), got {len(levels)}")
    if not all(0.0 <= x <= 1.0 for x in levels):
        raise RigError(f"light_levels must lie in 0..1, got {levels}")
    return levels


class SimScene:
    """One product on the plate of one rig, ready to render any of its views.

    Build it with :func:`build_scene`. ``pose`` (4, 4) maps the product frame to the rig frame;
    ``camera_offsets`` holds, per camera id, the real pose ``(R, t)`` at turntable angle 0
    where it differs from the calibration (off-calibration degradation).
    """

    def __init__(self, product: Product, rig: Rig, seed: int, pose: np.ndarray, appearance: Appearance,
                 degradations: Degradations):
        self.product = product
        self.rig = rig
        self.seed = int(seed)
        self.pose = np.asarray(pose, float)
        self.appearance = appearance
        self.degradations = degradations
        validate_cameras(degradations, [c.id for c in rig.cameras])
        for cam in rig.cameras:
            if np.any(cam.dist != 0):
                raise RigError(f"camera {cam.id}: the simulated rig renders ideal pinhole cameras; "
                               f"expected zero distortion, got {cam.dist.tolist()}")
        self.real_poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for i, cam in enumerate(rig.cameras):
            dR, dc = pose_offset(degradations, cam.id, self.seed, i)
            R = dR @ cam.R
            self.real_poses[cam.id] = (R, -R @ (cam.centre + dc))
        self.truth_mesh = product.mesh.copy()
        self.truth_mesh.apply_transform(self.pose)
        self._entry: tuple | None = None

    @property
    def camera_offsets(self) -> dict[str, dict]:
        out = {}
        for cam in self.rig.cameras:
            R, t = self.real_poses[cam.id]
            if not (np.allclose(R, cam.R) and np.allclose(t, cam.t)):
                out[cam.id] = {"R": R.tolist(), "t": t.tolist()}
        return out

    def _scene(self):
        """The pyrender scene of this product (built on first use, and again if the shared
        context was replaced)."""
        ctx = shared_context()
        entry = self._entry
        if entry is not None and entry[0] is ctx:
            return entry
        scene = OrderedScene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0, 0.0, 0.0])
        mesh, cull = _product_mesh(self.product, self.appearance, self.pose)
        scene.add(mesh)
        lights = []
        for light in self.rig.lights:
            if light.type == "directional":
                node = scene.add(pyrender.DirectionalLight(color=np.array(light.color), intensity=0.0), pose=light.pose)
                lights.append((light, node))
            elif light.type == "backdrop":
                lights.append((light, None))
            else:
                raise RigError(f"light channel {light.channel} '{light.name}': unknown type '{light.type}', "
                               f"expected directional or backdrop")
        cam_node = scene.add(pyrender.IntrinsicsCamera(1.0, 1.0, 0.0, 0.0, znear=ZNEAR_MM, zfar=ZFAR_MM))
        entry = (ctx, scene, lights, cam_node, cull)
        self._entry = entry
        return entry

    def view_pose(self, camera_id: str, turntable_deg: float) -> tuple[np.ndarray, np.ndarray]:
        """The real world-to-camera ``(R, t)`` of a view (the calibrated one unless the camera
        is off calibration)."""
        R, t = self.real_poses[camera_id]
        return R @ rotz(turntable_deg), t.copy()

    #: Product regions are rendered in sizes rounded up to this many pixels (few framebuffers).
    ROI_STEP = 64

    def _roi(self, camera: Camera, R: np.ndarray, t: np.ndarray) -> tuple[int, int, int, int]:
        """(x0, y0, w, h): the image region that can hold the product in that view (its
        bounding box projected, padded, sizes rounded up to ROI_STEP)."""
        lo, hi = self.truth_mesh.bounds
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        xc = corners @ R.T + t
        W, H = camera.width, camera.height
        if np.any(xc[:, 2] <= ZNEAR_MM):
            return 0, 0, W, H
        px = xc[:, :2] / xc[:, 2:] @ camera.K[:2, :2].T + camera.K[:2, 2]
        x0, y0 = np.floor(px.min(axis=0)).astype(int) - 3
        x1, y1 = np.ceil(px.max(axis=0)).astype(int) + 4
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
        if x1 <= x0 or y1 <= y0:
            return 0, 0, min(self.ROI_STEP, W), min(self.ROI_STEP, H)
        step = self.ROI_STEP
        w = min(-(-(x1 - x0) // step) * step, W)
        h = min(-(-(y1 - y0) // step) * step, H)
        return min(x0, W - w), min(y0, H - h), w, h

    def _set_view(self, entry, camera: Camera, turntable_deg: float) -> tuple[int, int, int, int]:
        """Point the scene's camera at one view, rendering only the product's region; returns
        that region (x0, y0, w, h)."""
        ctx, scene, lights, cam_node, _ = entry
        R, t = self.view_pose(camera.id, turntable_deg)
        x0, y0, w, h = self._roi(camera, R, t)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = t
        K = camera.K
        # pyrender's principal point counts from the pixel edge, OpenCV's from the first centre
        cam_node.camera = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5 - x0, K[1, 2] + 0.5 - y0,
                                                    znear=ZNEAR_MM, zfar=ZFAR_MM)
        scene.set_pose(cam_node, np.linalg.inv(T) @ _GL_TO_CV)
        ctx.offscreen.viewport_width, ctx.offscreen.viewport_height = w, h
        turn = np.eye(4)
        turn[:3, :3] = rotz(-turntable_deg)  # the lights stand still while the plate turns
        for light, node in lights:
            if node is not None:
                scene.set_pose(node, turn @ light.pose)
        return x0, y0, w, h

    def light_levels(self, light_levels: Sequence[float] | None) -> list[float]:
        """``light_levels`` checked against the rig's channels (``None``: all fully on)."""
        return check_light_levels(self.rig, light_levels)

    def _plate_image(self) -> PlateImage:
        # texels of about a pixel where the plate is nearest to the cameras
        size = PLATE_TEXTURE_PX if max(c.width for c in self.rig.cameras) > 1600 else PLATE_TEXTURE_PX // 2
        key = (plate_key(self.rig.plate), size)
        with render_lock:
            img = _plates.get(key)
            if img is None:
                while len(_plates) >= 2:
                    _plates.pop(next(iter(_plates)))
                img = _plates[key] = PlateImage(self.rig.plate, size)
        return img

    def _light_sums(self, levels: Sequence[float]) -> tuple[float, float]:
        """(irradiance on the plate from the directional lights, backdrop level) at ``levels``."""
        irradiance = 0.0  # on the plate (normal +Z), the sum over directional lights
        backdrop = 0.0
        for light in self.rig.lights:
            level = levels[light.channel]
            if light.type == "directional":
                irradiance += level * light.max_intensity * max(float(light.pose[2, 2]), 0.0)
            else:
                backdrop += level * light.max_intensity
        return irradiance, backdrop

    def _empty(self, camera_id: str, turntable_deg: float, levels: Sequence[float], calibrated: bool = False) -> np.ndarray:
        """(h, w, 3) uint8 RGB: the plate and backdrop of a view, without the product (seen
        from the camera's calibrated pose when ``calibrated``, else from its real one)."""
        import cv2

        cam = self.rig.camera(camera_id)
        irradiance, backdrop = self._light_sums(levels)
        if calibrated:
            R, t = cam.R @ rotz(turntable_deg), cam.t.copy()
        else:
            R, t = self.view_pose(camera_id, turntable_deg)
        albedo, cover = self._plate_image().warp(cam.K, R, t, cam.width, cam.height)
        # matte plate, shaded as pyrender shades a dielectric: (1 - 0.04) * albedo / pi * E
        gain = (0.96 / math.pi * irradiance) ** (1 / 2.2)
        under = cv2.convertScaleAbs(albedo, alpha=gain)
        back = [c * 255.0 * backdrop ** (1 / 2.2) for c in self.rig.plate.backdrop_colour]
        if max(back) > 0:
            inv_cover = cv2.merge([cv2.bitwise_not(cover)] * 3)
            under = cv2.add(under, cv2.multiply(inv_cover, (*back, 0.0), scale=1 / 255.0))
        return under

    def render_background(self, camera_id: str, turntable_deg: float,
                          light_levels: Sequence[float] | None = None) -> np.ndarray:
        """(h, w, 3) uint8 RGB image of the empty rig (plate and backdrop, no product) before
        the sensor: what the camera saw from its calibrated pose when the rig was calibrated."""
        return self._empty(camera_id, turntable_deg, self.light_levels(light_levels), calibrated=True)

    def render_clean(self, camera_id: str, turntable_deg: float,
                     light_levels: Sequence[float] | None = None) -> np.ndarray:
        """(h, w, 3) uint8 RGB image before the sensor (no noise, blur or exposure change)."""
        from pyrender.constants import RenderFlags
        import cv2

        cam = self.rig.camera(camera_id)
        levels = self.light_levels(light_levels)
        with render_lock:
            for attempt in (0, 1):
                entry = self._scene()
                ctx, scene, lights, cam_node, cull = entry
                x0, y0, w, h = self._set_view(entry, cam, turntable_deg)
                for light, node in lights:
                    if node is not None:
                        node.light.intensity = levels[light.channel] * light.max_intensity
                flags = RenderFlags.RGBA | (0 if cull else RenderFlags.SKIP_CULL_FACES)
                try:
                    rgba, _ = render_scene(ctx, scene, flags, 4)
                    break
                except ContextLost:
                    if attempt:
                        raise RenderError("the OpenGL context was lost twice while rendering") from None
        under = self._empty(camera_id, turntable_deg, levels)
        # the product pass is premultiplied by its coverage
        roi = under[y0:y0 + h, x0:x0 + w]
        inv_alpha = cv2.merge([cv2.bitwise_not(np.ascontiguousarray(rgba[..., 3]))] * 3)
        roi[:] = cv2.add(cv2.cvtColor(np.ascontiguousarray(rgba), cv2.COLOR_RGBA2RGB),
                         cv2.multiply(roi, inv_alpha, scale=1 / 255.0))
        return under

    def render_view(self, camera_id: str, turntable_deg: float, light_levels: Sequence[float] | None,
                    noise_seed: int) -> np.ndarray:
        """The image camera ``camera_id`` delivers with the plate at ``turntable_deg`` under
        ``light_levels`` (one 0..1 level per rig light channel): (h, w, 3) uint8, RGB channel
        order, with the scene's sensor degradations drawn from ``noise_seed``."""
        img = self.render_clean(camera_id, turntable_deg, light_levels)
        return apply_sensor(img, self.degradations, noise_seed)

    def render_truth(self, camera_id: str, turntable_deg: float) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth of one view: ``mask`` (h, w) uint8 0/255 (255 = product, small interior
        holes filled) and ``depth`` (h, w) float32, camera-frame z in mm, 0 off the product.
        Single sample at pixel centres, from the camera's real pose."""
        from pyrender.constants import RenderFlags

        cam = self.rig.camera(camera_id)
        with render_lock:
            for attempt in (0, 1):
                entry = self._scene()
                x0, y0, w, h = self._set_view(entry, cam, turntable_deg)
                try:
                    part = render_scene(entry[0], entry[1], RenderFlags.DEPTH_ONLY | RenderFlags.SKIP_CULL_FACES, 0)
                    break
                except ContextLost:
                    if attempt:
                        raise RenderError("the OpenGL context was lost twice while rendering") from None
        depth = np.zeros((cam.height, cam.width), np.float32)
        depth[y0:y0 + h, x0:x0 + w] = part
        return fill_small_holes(depth > 0), depth


def fill_small_holes(mask: np.ndarray, fraction: float = HOLE_FILL_FRACTION) -> np.ndarray:
    """(h, w) uint8 0/255 of boolean ``mask`` with its enclosed holes (background regions not
    connected to the image border) smaller than ``fraction`` of the mask's area filled."""
    import cv2

    h, w = mask.shape
    m = np.zeros((h + 2, w + 2), np.uint8)
    m[1:-1, 1:-1] = mask
    flood = m.copy()
    cv2.floodFill(flood, None, (0, 0), 2)  # 4-connected background reached from outside
    holes = (flood[1:-1, 1:-1] == 0).astype(np.uint8)
    out = mask.astype(np.uint8)
    if holes.any():
        n, labels, stats, _ = cv2.connectedComponentsWithStats(holes, connectivity=4)
        small = stats[:, cv2.CC_STAT_AREA] < max(fraction * float(mask.sum()), 1.0)
        small[0] = False
        out |= small[labels].astype(np.uint8)
    return out * 255


def build_scene(product: Product, rig: Rig, seed: int, degradations: Degradations | None = None,
                yaw_deg: float | None = None, offset_mm: tuple[float, float] | None = None,
                appearance: Appearance | str | None = None) -> SimScene:
    """The scene of ``product`` on ``rig`` for capture ``seed``: the seed fixes the placement
    (random yaw and a small offset unless given) and the appearance (random unless given, an
    :class:`Appearance` or one of its kinds)."""
    rng_place = np.random.default_rng([int(seed) & 0xFFFFFFFF, 11])
    rng_look = np.random.default_rng([int(seed) & 0xFFFFFFFF, 12])
    yaw, dx, dy = random_placement(rng_place)
    if yaw_deg is not None:
        yaw = float(yaw_deg)
    if offset_mm is not None:
        dx, dy = float(offset_mm[0]), float(offset_mm[1])
    if not isinstance(appearance, Appearance):
        appearance = make_appearance(rng_look, product.mesh, appearance)
    return SimScene(product, rig, seed, placement_pose(yaw, dx, dy), appearance, degradations or Degradations())
