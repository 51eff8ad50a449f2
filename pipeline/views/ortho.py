"""Metric orthographic views of a product-frame mesh: the view axes, the rendering and the
comparison of two silhouettes on one pixel grid.

A product-frame point P appears in view ``v`` at column ``(P - origin_mm) . right / mm_per_px``
and row ``(P - origin_mm) . down / mm_per_px``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import trimesh

from pipeline.views.raster import rasterize

_H = float(np.sqrt(0.5))

#: name -> (look direction, image right, image down), product frame. Front looks along +Y
#: (front face toward -Y), the right view along -X (docs/architecture.md, Units and frames).
VIEW_AXES: dict[str, tuple[tuple[float, float, float], ...]] = {
    "front": ((0, 1, 0), (1, 0, 0), (0, 0, -1)),
    "rear": ((0, -1, 0), (-1, 0, 0), (0, 0, -1)),
    "right": ((-1, 0, 0), (0, 1, 0), (0, 0, -1)),
    "left": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),
    "top": ((0, 0, -1), (1, 0, 0), (0, -1, 0)),
    "bottom": ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
    # 45 degrees between the front and the right view: its half-width at height z is the
    # section's extent along (1, 1, 0) / sqrt(2), which the front, side and top views cannot see
    # where the widest sections hide the others from the top
    "front_right": ((-_H, _H, 0), (_H, _H, 0), (0, 0, -1)),
}
#: The six views of the paper (the diagonal one is for measurement only).
SIX_VIEWS = ("front", "rear", "left", "right", "top", "bottom")


@dataclass
class OrthoView:
    """One rendered orthographic view."""

    name: str
    silhouette: np.ndarray
    """(h, w) bool."""
    depth: np.ndarray
    """(h, w) float, mm along the look direction from the product origin; inf where empty."""
    origin_mm: np.ndarray
    """(3,) product-frame position of the centre of pixel (0, 0), mm."""
    look: np.ndarray
    right: np.ndarray
    down: np.ndarray
    mm_per_px: float

    def to_json(self) -> dict[str, Any]:
        h, w = self.silhouette.shape
        return {"width": w, "height": h, "origin_mm": self.origin_mm.tolist(), "right": self.right.tolist(),
                "down": self.down.tolist(), "look": self.look.tolist(), "mm_per_px": self.mm_per_px}

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """Product-frame surface points (n, 3) seen in the silhouette, and their (n, 2) pixel (row, col)."""
        ii, jj = np.nonzero(self.silhouette)
        P = (self.origin_mm + jj[:, None] * self.mm_per_px * self.right + ii[:, None] * self.mm_per_px * self.down
             + self.depth[ii, jj][:, None] * self.look)
        return P, np.stack([ii, jj], 1)


def render_ortho(mesh: trimesh.Trimesh, name: str, mm_per_px: float = 0.2, margin_mm: float = 2.0,
                 origin_mm: np.ndarray | None = None, size: tuple[int, int] | None = None) -> OrthoView:
    """Render one orthographic view of a product-frame mesh (mm).

    ``origin_mm`` and ``size`` (h, w) fix the pixel grid (to compare with another rendering);
    by default the grid covers the mesh plus ``margin_mm`` on a multiple of ``mm_per_px``.
    """
    look, right, down = (np.asarray(a, float) for a in VIEW_AXES[name])
    V = np.asarray(mesh.vertices, float)
    u = V @ right
    v = V @ down
    if origin_mm is None:
        u0 = np.floor((u.min() - margin_mm) / mm_per_px) * mm_per_px
        v0 = np.floor((v.min() - margin_mm) / mm_per_px) * mm_per_px
        w = int(np.ceil((u.max() + margin_mm - u0) / mm_per_px)) + 1
        h = int(np.ceil((v.max() + margin_mm - v0) / mm_per_px)) + 1
        origin_mm = u0 * right + v0 * down
    else:
        origin_mm = np.asarray(origin_mm, float)
        u0 = origin_mm @ right
        v0 = origin_mm @ down
        h, w = size
    xy = np.stack([(u - u0) / mm_per_px, (v - v0) / mm_per_px], 1)
    depth, _ = rasterize(xy, V @ look, mesh.faces, (h, w))
    return OrthoView(name, np.isfinite(depth), depth, origin_mm, look, right, down, mm_per_px)


def silhouette_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (h, w) bool silhouettes on the same pixel grid."""
    return float((a & b).sum() / max(int((a | b).sum()), 1))


def boundary_error_px(a: np.ndarray, b: np.ndarray) -> float:
    """Median distance (px) from the boundary pixels of silhouette ``a`` to the boundary of ``b``
    (same pixel grid; a boundary pixel is a silhouette pixel with a background 8-neighbour)."""
    def edge(m: np.ndarray) -> np.ndarray:
        m8 = m.astype(np.uint8)
        return (m8 - cv2.erode(m8, np.ones((3, 3), np.uint8))) > 0

    ea = edge(a)
    if not ea.any():
        return float("inf")
    dist = cv2.distanceTransform((~edge(b)).astype(np.uint8), cv2.DIST_L2, 5)
    return float(np.median(dist[ea]))


def shift_to_grid(sil: np.ndarray, entry: dict[str, Any], ref_entry: dict[str, Any], shape: tuple[int, int]) -> np.ndarray:
    """Silhouette ``sil`` of a view described by ``entry`` (its views.json entry) put on the pixel
    grid of ``ref_entry`` (same view name and scale, another origin), cropped to ``shape``;
    whole pixels."""
    d = np.round((np.asarray(entry["origin_mm"]) - np.asarray(ref_entry["origin_mm"])) / ref_entry["mm_per_px"]).astype(int)
    dc, dr = int(d @ np.asarray(ref_entry["right"])), int(d @ np.asarray(ref_entry["down"]))
    out = np.zeros(shape, bool)
    h, w = sil.shape
    r0, c0 = max(dr, 0), max(dc, 0)
    r1, c1 = min(dr + h, shape[0]), min(dc + w, shape[1])
    if r1 > r0 and c1 > c0:
        out[r0:r1, c0:c1] = sil[r0 - dr:r1 - dr, c0 - dc:c1 - dc]
    return out
