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
product composited over it (see :class:`_PlateImage`).

One OpenGL context and renderer is kept for the whole process (creating one is slow), with
framebuffers for the few region sizes rendered; :func:`release_renderers` frees it.
"""
from __future__ import annotations

import math
import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Sequence

import numpy as np

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
if not hasattr(np, "infty"):  # pyrender 0.1.45 uses the alias that numpy 2 removed
    np.infty = np.inf

import pyrender  # noqa: E402

from sim.degrade import Degradations, apply_sensor, pose_offset, validate_cameras  # noqa: E402
from sim.errors import RenderError, RigError  # noqa: E402
from sim.products import Appearance, Product, make_appearance, texture_layout  # noqa: E402
from sim.rig import ARUCO_CELLS, MAX_OFFSET_MM, Camera, Plate, Rig, random_placement, rotz  # noqa: E402,F401

ZNEAR_MM = 20.0
ZFAR_MM = 8000.0
PLATE_TEXTURE_PX = 2048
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


# ---------------------------------------------------------------- renderers


class _Renderer(pyrender.Renderer):
    """pyrender's renderer with a switch between its 4x multisampled framebuffer and a
    single-sample one (``samples = 0``) that samples depth at pixel centres."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.samples = 4
        self._fb_sets: "OrderedDict[tuple[int, int, int], tuple]" = OrderedDict()

    _FB_ATTRS = ("_main_fb", "_main_cb", "_main_db", "_main_fb_ms", "_main_cb_ms", "_main_db_ms", "_main_fb_dims")
    #: Memory kept in framebuffer sets, one per (samples, width, height) rendered, bytes.
    FB_BUDGET = 96 << 20

    def _configure_main_framebuffer(self):
        from OpenGL.GL import (GL_DEPTH_COMPONENT24, GL_RENDERBUFFER, GL_RGBA, glBindRenderbuffer,
                               glRenderbufferStorageMultisample)

        key = (self.samples, self.viewport_width, self.viewport_height)
        fbs = self._fb_sets.get(key)
        if fbs is not None:
            self._fb_sets.move_to_end(key)
            for name, value in zip(self._FB_ATTRS, fbs):
                setattr(self, name, value)
            return
        def size(k):  # colour + depth, 4 bytes each, multisampled and resolved
            return k[1] * k[2] * 8 * (max(k[0], 1) + 1)

        while self._fb_sets and sum(map(size, self._fb_sets)) + size(key) > self.FB_BUDGET:
            _, old = self._fb_sets.popitem(last=False)
            for name, value in zip(self._FB_ATTRS, old):
                setattr(self, name, value)
            self._delete_main_framebuffer()
        for name in self._FB_ATTRS[:-1]:
            setattr(self, name, None)
        self._main_fb_dims = (None, None)
        super()._configure_main_framebuffer()
        if self.samples != 4:
            w, h = self.viewport_width, self.viewport_height
            glBindRenderbuffer(GL_RENDERBUFFER, self._main_cb_ms)
            glRenderbufferStorageMultisample(GL_RENDERBUFFER, self.samples, GL_RGBA, w, h)
            glBindRenderbuffer(GL_RENDERBUFFER, self._main_db_ms)
            glRenderbufferStorageMultisample(GL_RENDERBUFFER, self.samples, GL_DEPTH_COMPONENT24, w, h)
        self._fb_sets[key] = tuple(getattr(self, n) for n in self._FB_ATTRS)

    def _read_main_framebuffer(self, scene, flags):
        """As pyrender's, but a colour pass reads back colour only (pyrender also reads and
        linearises the depth buffer, which costs as much as the colour)."""
        from OpenGL.GL import (GL_COLOR_BUFFER_BIT, GL_DRAW_FRAMEBUFFER, GL_LINEAR, GL_READ_FRAMEBUFFER, GL_RGBA,
                               GL_UNSIGNED_BYTE, glBindFramebuffer, glBlitFramebuffer, glReadPixels)
        from pyrender.constants import RenderFlags

        if flags & RenderFlags.DEPTH_ONLY or not flags & RenderFlags.RGBA:
            return super()._read_main_framebuffer(scene, flags)
        width, height = self._main_fb_dims
        glBindFramebuffer(GL_READ_FRAMEBUFFER, self._main_fb_ms)
        glBindFramebuffer(GL_DRAW_FRAMEBUFFER, self._main_fb)
        glBlitFramebuffer(0, 0, width, height, 0, 0, width, height, GL_COLOR_BUFFER_BIT, GL_LINEAR)
        glBindFramebuffer(GL_READ_FRAMEBUFFER, self._main_fb)
        buf = glReadPixels(0, 0, width, height, GL_RGBA, GL_UNSIGNED_BYTE)
        color = np.frombuffer(buf, dtype=np.uint8).reshape((height, width, 4))
        return np.flip(color, axis=0), None

    def delete(self):
        for fbs in self._fb_sets.values():
            for name, value in zip(self._FB_ATTRS, fbs):
                setattr(self, name, value)
            self._delete_main_framebuffer()
        self._fb_sets.clear()
        super().delete()


@dataclass
class _Context:
    offscreen: pyrender.OffscreenRenderer
    renderer: _Renderer


# One OpenGL context for every resolution: framebuffers are kept per size, and meshes uploaded
# to one context cannot be drawn in another. (pyrender's EGL platform terminates the shared
# EGL display when any of its renderers is deleted, which would end every other context.)
_ctx: _Context | None = None
_lock = threading.RLock()


def _context() -> _Context:
    global _ctx
    with _lock:
        if _ctx is None:
            try:
                off = pyrender.OffscreenRenderer(64, 64)
            except Exception as exc:
                raise RenderError(f"cannot create a headless renderer "
                                  f"(PYOPENGL_PLATFORM={os.environ.get('PYOPENGL_PLATFORM')}): {exc}") from exc
            off._renderer = _Renderer(64, 64)
            _ctx = _Context(off, off._renderer)
            _release_current(_ctx)
        return _ctx


def _release_current(ctx: _Context) -> None:
    """Detach the context from this thread (pyrender's EGL platform leaves it current, and a
    context current in one thread cannot be made current in another)."""
    platform = ctx.offscreen._platform
    if os.environ.get("PYOPENGL_PLATFORM") == "egl" and getattr(platform, "_egl_display", None) is not None:
        from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE, eglMakeCurrent

        eglMakeCurrent(platform._egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)


class _ContextLost(Exception):
    """The shared EGL display was terminated by another renderer in this process."""


def _render(ctx: _Context, scene: pyrender.Scene, flags: int, samples: int):
    """Render ``scene`` in the shared context ``ctx`` with that many samples per pixel."""
    global _ctx
    from OpenGL.error import GLError

    ctx.renderer.samples = samples
    try:
        return ctx.offscreen.render(scene, flags=flags)
    except GLError as exc:
        if "eglMakeCurrent" in str(exc):
            _ctx = None
            raise _ContextLost() from exc
        raise RenderError(f"rendering failed: {exc}") from exc
    finally:
        ctx.renderer.samples = 4
        if _ctx is ctx:
            _release_current(ctx)


def release_renderers() -> None:
    """Free the renderer and its OpenGL context (a later render creates a new one)."""
    global _ctx
    with _lock:
        if _ctx is not None:
            ctx, _ctx = _ctx, None
            ctx.offscreen.delete()


# ---------------------------------------------------------------- static scene parts


def plate_texture(plate: Plate, size: int = PLATE_TEXTURE_PX) -> np.ndarray:
    """(size, size, 3) uint8 RGB image of the plate top seen from above (X right, Y up), the
    markers printed on white quiet zones; covers the plate's bounding square."""
    import cv2

    D = plate.diameter
    img = np.empty((size, size, 3), np.uint8)
    img[:] = np.array([int(round(255 * c)) for c in plate.colour], np.uint8)
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, plate.dictionary))
    cell_px = 40
    m_px = ARUCO_CELLS * cell_px

    def to_px(xy: np.ndarray) -> np.ndarray:  # rig mm -> texture pixel-centre coordinates
        return np.stack([(xy[:, 0] + D / 2) / D * size - 0.5, (D / 2 - xy[:, 1]) / D * size - 0.5], axis=1)

    for m in plate.markers:
        corners = m.corners[:, :2]
        centre = corners.mean(axis=0)
        zone = centre + (corners - centre) * (ARUCO_CELLS + 2) / ARUCO_CELLS
        cv2.fillConvexPoly(img, np.round(to_px(zone) * 16).astype(np.int32), (255, 255, 255), cv2.LINE_AA, 4)
        marker = cv2.aruco.generateImageMarker(dictionary, m.id, m_px, borderBits=1)
        src = np.array([[-0.5, -0.5], [m_px - 0.5, -0.5], [m_px - 0.5, m_px - 0.5], [-0.5, m_px - 0.5]], np.float32)
        H = cv2.getPerspectiveTransform(src, to_px(corners).astype(np.float32))
        warped = cv2.warpPerspective(marker, H, (size, size), flags=cv2.INTER_AREA, borderValue=255)
        inside = cv2.warpPerspective(np.full_like(marker, 255), H, (size, size), flags=cv2.INTER_LINEAR)
        a = inside.astype(np.float32)[..., None] / 255.0
        img[:] = (img * (1 - a) + warped[..., None].astype(np.float32) * a).round().astype(np.uint8)
    return img


class _PlateImage:
    """The plate top as a pyramid of linear-light, premultiplied RGBA albedo images (the disc's
    alpha 1 inside, 0 outside), warped into each view through the plane-to-image homography.

    The plate is a flat matte plane below everything else in the scene, so every ray that hits
    it meets the product first if at all: compositing the product pass over the warped plate is
    exact, and it is far cheaper on a software rasteriser than shading the plate there."""

    def __init__(self, plate: Plate, size: int):
        import cv2

        self.diameter = plate.diameter
        srgb = plate_texture(plate, size).astype(np.float32) / 255.0
        lin = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
        # pyrender encodes with a pure power 1/2.2, so shading by a scalar irradiance E is a
        # scale by E^(1/2.2) of the encoded albedo: keep the encoded albedo, premultiplied
        enc = lin ** (1 / 2.2)
        c = (np.arange(size) + 0.5) / size * 2.0 - 1.0
        r = np.hypot(c[None, :], c[:, None]) * (size / 2.0)
        alpha = np.clip(size / 2.0 - r + 0.5, 0.0, 1.0).astype(np.float32)
        self.rgb = [np.clip(np.rint(enc * alpha[..., None] * 255.0), 0, 255).astype(np.uint8)]
        self.cover = [np.clip(np.rint(alpha * 255.0), 0, 255).astype(np.uint8)]
        while self.rgb[-1].shape[0] > 128:  # box-filter halving keeps texel centres aligned
            half = self.rgb[-1].shape[0] // 2
            self.rgb.append(cv2.resize(self.rgb[-1], (half, half), interpolation=cv2.INTER_AREA))
            self.cover.append(cv2.resize(self.cover[-1], (half, half), interpolation=cv2.INTER_AREA))

    def warp(self, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int) -> np.ndarray:
        """The plate in that view: (height, width, 3) uint8 albedo as pyrender encodes colour
        (a power 1/2.2 of linear) premultiplied by coverage, and (height, width) uint8 coverage."""
        import cv2

        D = self.diameter
        G = K @ np.column_stack([R[:, 0], R[:, 1], t])  # plate (x, y, 1) -> image
        hom = []
        for lvl in self.rgb:
            n = lvl.shape[0]
            S = np.array([[D / n, 0.0, D / (2 * n) - D / 2], [0.0, -D / n, D / 2 - D / (2 * n)], [0.0, 0.0, 1.0]])
            hom.append(G @ S)
        # pick the level whose texels are about one pixel at the plate centre (geometric mean
        # of the two directions): finer ones alias, coarser ones blur
        H0 = hom[0]
        c = self.rgb[0].shape[0] / 2.0
        p = np.array([[c, c, 1.0], [c + 1, c, 1.0], [c, c + 1, 1.0]]) @ H0.T
        p = p[:, :2] / p[:, 2:]
        px_per_texel = math.sqrt(np.linalg.norm(p[1] - p[0]) * np.linalg.norm(p[2] - p[0]))
        k = int(np.clip(math.floor(math.log2(max(1.0 / max(px_per_texel, 1e-9), 1.0))), 0, len(self.rgb) - 1))
        kw = dict(flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return (cv2.warpPerspective(self.rgb[k], hom[k], (width, height), **kw),
                cv2.warpPerspective(self.cover[k], hom[k], (width, height), **kw))


def _plate_key(plate: Plate) -> tuple:
    return (plate.diameter, plate.colour, plate.dictionary, plate.marker_size,
            tuple((m.id, m.corners.round(6).tobytes()) for m in plate.markers))


_plates: dict[tuple, _PlateImage] = {}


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


def _srgb_to_linear(c: float) -> float:
    return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4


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
        ctx = _context()
        entry = self._entry
        if entry is not None and entry[0] is ctx:
            return entry
        scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0, 0.0, 0.0])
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

    def _plate_image(self) -> _PlateImage:
        # texels of about a pixel where the plate is nearest to the cameras
        size = PLATE_TEXTURE_PX if max(c.width for c in self.rig.cameras) > 1600 else PLATE_TEXTURE_PX // 2
        key = (_plate_key(self.rig.plate), size)
        with _lock:
            img = _plates.get(key)
            if img is None:
                while len(_plates) >= 2:
                    _plates.pop(next(iter(_plates)))
                img = _plates[key] = _PlateImage(self.rig.plate, size)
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
        with _lock:
            for attempt in (0, 1):
                entry = self._scene()
                ctx, scene, lights, cam_node, cull = entry
                x0, y0, w, h = self._set_view(entry, cam, turntable_deg)
                for light, node in lights:
                    if node is not None:
                        node.light.intensity = levels[light.channel] * light.max_intensity
                flags = RenderFlags.RGBA | (0 if cull else RenderFlags.SKIP_CULL_FACES)
                try:
                    rgba, _ = _render(ctx, scene, flags, 4)
                    break
                except _ContextLost:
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
        with _lock:
            for attempt in (0, 1):
                entry = self._scene()
                x0, y0, w, h = self._set_view(entry, cam, turntable_deg)
                try:
                    part = _render(entry[0], entry[1], RenderFlags.DEPTH_ONLY | RenderFlags.SKIP_CULL_FACES, 0)
                    break
                except _ContextLost:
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
