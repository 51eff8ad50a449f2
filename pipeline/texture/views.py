"""The calibrated views a texture is baked from, and each one made ready for the kernel.

A `BakeView` is one image with its camera (OpenCV: ``x_cam = R X + t``, X in the rig frame at the
view's turntable angle, mm) and a reader of its image and product mask. `prepare_view` crops it
to where the model projects and computes what the sampling kernel reads there: the image in
linear light (its exposure divided out); the model's own depth (rendered with
`pipeline.views.raster` through the same projection: the visibility test); the distance to the
edge of the product's mask and of the model's outline; and the sharpness term.

`Lighting` holds the rig's known lights: a direction towards each directional light and its
RGB radiance at the capture's levels. The lights stand still while the plate, and the rig frame
with it, turns: at turntable angle a a light's direction in the rig frame is turned by -a.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from pipeline.texture.errors import TextureError
from pipeline.views.raster import rasterize
from rigformat import project

#: Pixels around the model's projection kept in a view's crop.
CROP_MARGIN_PX = 4


@dataclass
class BakeView:
    """One calibrated image of the product."""

    name: str
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    """(3, 3) rig frame -> camera, at this view's turntable angle."""
    t: np.ndarray
    turntable_deg: float
    read: Callable[[], tuple[np.ndarray, np.ndarray]]
    """Reads (image (h, w, 3) uint8 RGB, product mask (h, w) bool)."""
    exposure: float = 1.0
    """The view's relative exposure (1: nominal), divided out of its linear colours."""


def _rotation(axis: np.ndarray, deg: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    th = math.radians(deg)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(th) * k + (1 - math.cos(th)) * k @ k


@dataclass
class Lighting:
    """The rig's directional lights: ``directions`` (L, 3) unit vectors towards each light in the
    rig frame at turntable angle 0, ``radiance`` (L, 3) RGB, and the turntable's ``axis``."""

    directions: np.ndarray
    radiance: np.ndarray
    axis: np.ndarray

    def in_product(self, turntable_deg: float, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(directions in the product frame of ``pose`` at that turntable angle, radiance)."""
        rig = self.directions @ _rotation(self.axis, -turntable_deg).T
        return np.ascontiguousarray(rig @ np.asarray(pose, float)[:3, :3]), np.ascontiguousarray(self.radiance, float)


def decode_table(transfer: str) -> np.ndarray:
    """(256,) float32: 8-bit image value -> linear light, for the cameras' ``transfer``."""
    x = np.arange(256, dtype=np.float64) / 255.0
    if transfer == "srgb":
        lin = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
    else:
        lin = x ** 2.2
    return lin.astype(np.float32)


@dataclass
class PreparedView:
    """A view's crop as the sampling kernel reads it (see the module docstring)."""

    Rm: np.ndarray
    """(3, 3) product frame -> camera."""
    tm: np.ndarray
    K: np.ndarray
    """The crop's camera matrix."""
    dist: np.ndarray
    centre: np.ndarray
    """(3,) camera centre, product frame."""
    image: np.ndarray
    """(h, w, 3) float32 linear RGB."""
    depth: np.ndarray
    edge: np.ndarray
    sharp: np.ndarray


def _crop_box(uv: np.ndarray, width: int, height: int) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) around the projected points, inside the image; None when outside."""
    uv = uv[np.all(np.isfinite(uv), axis=1)]
    if len(uv) == 0:
        return None
    x0, y0 = np.floor(uv.min(axis=0)).astype(int) - CROP_MARGIN_PX
    x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + CROP_MARGIN_PX + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    return None if x1 - x0 < 2 or y1 - y0 < 2 else (int(x0), int(y0), int(x1), int(y1))


def _read_checked(view: BakeView) -> tuple[np.ndarray, np.ndarray]:
    image, mask = view.read()
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise TextureError(f"view {view.name}: the image is {image.dtype} {image.shape}, expected (h, w, 3) uint8 RGB")
    if mask.shape != image.shape[:2]:
        raise TextureError(f"view {view.name}: the product mask is {mask.shape[1]}x{mask.shape[0]} px but the image "
                           f"is {image.shape[1]}x{image.shape[0]} px: the mask does not match its image")
    return image, mask.astype(bool)


def _model_depth(uv: np.ndarray, z: np.ndarray, faces: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(h, w) float32 depth of the model's nearest surface (mm; inf where it is not), rendered by
    interpolating 1 / z across each projected triangle (exact under perspective)."""
    ok = np.all(z[faces] > 1e-6, axis=1) & np.all(np.isfinite(uv[faces]).reshape(len(faces), -1), axis=1)
    with np.errstate(divide="ignore"):
        inv = np.where(z > 1e-6, -1.0 / z, 0.0)
    zb, _ = rasterize(np.nan_to_num(uv, nan=-1e6), inv, faces[ok], shape)
    with np.errstate(divide="ignore"):
        return np.where(np.isfinite(zb), -1.0 / zb, np.inf).astype(np.float32)


def _sharpness(lin: np.ndarray, inside: np.ndarray, weight: float) -> np.ndarray:
    """1 + ``weight`` x the local gradient magnitude (5 px box) over its mean on the product, at most 4."""
    if weight <= 0 or not inside.any():
        return np.ones(lin.shape[:2], np.float32)
    grey = cv2.cvtColor(lin, cv2.COLOR_RGB2GRAY)
    g = cv2.magnitude(cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3))
    g = cv2.blur(g, (5, 5))
    ref = float(cv2.mean(g, mask=inside.astype(np.uint8))[0])
    if ref <= 1e-9:
        return np.ones(lin.shape[:2], np.float32)
    return (1.0 + weight * np.minimum(g / ref, 4.0)).astype(np.float32)


def prepare_view(view: BakeView, vertices: np.ndarray, faces: np.ndarray, pose: np.ndarray, table: np.ndarray,
                 sharpness_weight: float) -> PreparedView | None:
    """``view`` cropped to the model (product-frame ``vertices`` and ``faces`` placed by ``pose``)
    and made ready for the kernel; None where the model does not project into its image."""
    pose = np.asarray(pose, float)
    Rm = view.R @ pose[:3, :3]
    tm = view.R @ pose[:3, 3] + view.t
    uv, z = project(vertices, view.K, view.dist, Rm, tm)
    image, mask = _read_checked(view)
    height, width = mask.shape
    box = _crop_box(uv[z > 1e-6], width, height)
    if box is None:
        return None
    x0, y0, x1, y1 = box
    uvc = uv - np.array([x0, y0], float)
    depth = _model_depth(uvc, z, np.asarray(faces, np.int64), (y1 - y0, x1 - x0))
    crop_mask = mask[y0:y1, x0:x1]
    inside = crop_mask & np.isfinite(depth)
    lin = cv2.LUT(np.ascontiguousarray(image[y0:y1, x0:x1]), table.reshape(1, 256)) / np.float32(view.exposure)
    edge = cv2.distanceTransform(inside.astype(np.uint8), cv2.DIST_L2, 3)
    K = np.array(view.K, float)
    K[0, 2] -= x0
    K[1, 2] -= y0
    return PreparedView(Rm, tm, K, np.asarray(view.dist, float), -Rm.T @ tm, lin, depth, edge,
                        _sharpness(lin, inside, sharpness_weight))
