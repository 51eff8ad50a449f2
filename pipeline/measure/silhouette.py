"""Silhouette curves of the orthographic views (paper, section 3.4).

The outer contour of each silhouette is found with `cv2.findContours` (the largest external
contour is the product; specks are dropped), its edges are refined to sub-pixel positions on a
lightly blurred copy of the mask (the 0.5 crossing of the grey level, linearly interpolated),
and the half-profiles are smoothed with a 1D median filter along Z.

Pixel geometry (views stage): a product-frame point P is at column (P - origin) . right / s
and row (P - origin) . down / s, s the scale in mm per pixel, pixel centres at integers.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.ndimage import map_coordinates, median_filter

from pipeline.measure.errors import CutOffError, EmptyViewError, MeasureError

#: Blur of the mask before the sub-pixel edge search, pixels (Gaussian sigma).
EDGE_SIGMA_PX = 0.8
#: Fewest pixels a silhouette must hold to be a product.
MIN_AREA_PX = 50


@dataclass
class View:
    """One orthographic silhouette with its pixel geometry."""

    name: str
    mask: np.ndarray  # (h, w) bool
    origin_mm: np.ndarray
    right: np.ndarray
    down: np.ndarray
    mm_per_px: float
    path: str = ""

    def pixel_of(self, P: np.ndarray) -> np.ndarray:
        """(n, 2) (col, row) float of product-frame points (n, 3)."""
        d = np.atleast_2d(P) - self.origin_mm
        return np.stack([d @ self.right, d @ self.down], 1) / self.mm_per_px

    def point_of(self, col: np.ndarray, row: np.ndarray) -> np.ndarray:
        """(n, 3) product-frame points (on the view's image plane through the origin)."""
        col, row = np.asarray(col, float), np.asarray(row, float)
        return (self.origin_mm + col[..., None] * self.mm_per_px * self.right
                + row[..., None] * self.mm_per_px * self.down)


def load_views(views_dir: Path, names=("front", "right", "top"), optional=("front_right",)) -> dict[str, View]:
    """The silhouettes named in ``views_dir/views.json`` (views stage output): every one of
    ``names``, and those of ``optional`` that the views stage wrote."""
    views_dir = Path(views_dir)
    doc_path = views_dir / "views.json"
    if not doc_path.is_file():
        raise MeasureError(f"{doc_path} is missing: the views stage has not run")
    try:
        doc = json.loads(doc_path.read_text())
    except ValueError as exc:
        raise MeasureError(f"{doc_path} is not readable JSON: {exc}") from exc
    out = {}
    for name in (*names, *optional):
        e = doc.get("views", {}).get(name)
        if e is None and name in optional:
            continue
        if e is None:
            raise MeasureError(f"{doc_path} has no '{name}' view; expected the views {', '.join(names)}")
        p = views_dir / e.get("silhouette", f"silhouette_{name}.png")
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise MeasureError(f"silhouette {p} of the '{name}' view is missing or unreadable")
        if img.shape != (int(e["height"]), int(e["width"])):
            raise MeasureError(f"silhouette {p} is {img.shape[1]}x{img.shape[0]} px, views.json says {e['width']}x{e['height']}")
        out[name] = View(name, img > 127, np.asarray(e["origin_mm"], float), np.asarray(e["right"], float),
                         np.asarray(e["down"], float), float(e.get("mm_per_px", doc.get("mm_per_px"))), str(p))
    return out


def product_blob(view: View) -> np.ndarray:
    """(h, w) bool: the filled largest external contour of the silhouette.

    Raises EmptyViewError when there is none, CutOffError when it touches the image border.
    """
    m = view.mask.astype(np.uint8)
    cnts, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not cnts:
        raise EmptyViewError(f"the '{view.name}' view ({view.path or 'silhouette'}) is empty: no product on the plate")
    c = max(cnts, key=cv2.contourArea)
    if cv2.contourArea(c) < MIN_AREA_PX:
        raise EmptyViewError(f"the '{view.name}' view holds only specks ({cv2.contourArea(c):.0f} px); expected a product of at least {MIN_AREA_PX} px")
    blob = np.zeros_like(m)
    cv2.drawContours(blob, [c], -1, 1, thickness=cv2.FILLED)
    blob = blob.astype(bool)  # the outline filled: holes inside a silhouette do not count
    h, w = m.shape
    pts = c.reshape(-1, 2)
    if pts[:, 0].min() <= 0 or pts[:, 1].min() <= 0 or pts[:, 0].max() >= w - 1 or pts[:, 1].max() >= h - 1:
        sides = [s for s, hit in (("left", pts[:, 0].min() <= 0), ("top", pts[:, 1].min() <= 0),
                                  ("right", pts[:, 0].max() >= w - 1), ("bottom", pts[:, 1].max() >= h - 1)) if hit]
        raise CutOffError(f"the product touches the {' and '.join(sides)} border of the '{view.name}' view "
                          f"({w}x{h} px): part of it is cut off; expected a margin around the silhouette")
    return blob


@dataclass
class Profile:
    """A half-profile of a vertical view: for each pixel row (bottom to top) its height z and
    the half-size measured from the axis (mean of the two sides: symmetry enforced)."""

    view: str
    z: np.ndarray          # (n,) mm, row centres, ascending
    half: np.ndarray       # (n,) mm, median filtered
    raw_half: np.ndarray   # (n,) mm, before the median filter
    centre: np.ndarray     # (n,) mm, (left + right) / 2 along the view's right axis
    left: np.ndarray       # (n,) mm
    right: np.ndarray      # (n,) mm
    z_bottom: float        # mm, bottom edge of the silhouette
    z_top: float           # mm, top edge
    mm_per_px: float
    rows: np.ndarray = field(default_factory=lambda: np.zeros(0, int))

    @property
    def height(self) -> float:
        return self.z_top - self.z_bottom

    def at(self, zq) -> np.ndarray:
        return np.interp(zq, self.z, self.half, left=0.0, right=0.0)

    def mean_over(self, z0: float, z1: float) -> float:
        sel = (self.z >= z0) & (self.z <= z1)
        if not sel.any():
            return float(self.at((z0 + z1) / 2))
        return float(np.median(self.half[sel]))


def _subpixel_edges(blob: np.ndarray, rows: np.ndarray, jl: np.ndarray, jr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left and right edges (float column) of each row: the 0.5 crossing of the blurred mask
    next to the outermost pixels; the binary edge (outermost centre +- 0.5) where the blurred
    crossing is not within a pixel of it (corners, one-row features)."""
    g = cv2.GaussianBlur(blob.astype(np.float32), (0, 0), EDGE_SIGMA_PX)
    h, w = g.shape
    off = np.arange(-2, 3)
    right = jr + 0.5
    left = jl - 0.5
    cols = np.clip(jr[:, None] + off, 0, w - 1)
    v = g[rows[:, None], cols]
    for k in range(len(off) - 1):  # last crossing from inside (>= .5) to outside (< .5)
        a, b = v[:, k], v[:, k + 1]
        hit = (a >= 0.5) & (b < 0.5)
        x = cols[:, k] + (a - 0.5) / np.maximum(a - b, 1e-9)
        ok = hit & (np.abs(x - (jr + 0.5)) <= 1.0)
        right = np.where(ok, x, right)
    cols = np.clip(jl[:, None] - off, 0, w - 1)
    v = g[rows[:, None], cols]
    for k in range(len(off) - 1):
        a, b = v[:, k], v[:, k + 1]
        hit = (a >= 0.5) & (b < 0.5)
        x = cols[:, k] - (a - 0.5) / np.maximum(a - b, 1e-9)
        ok = hit & (np.abs(x - (jl - 0.5)) <= 1.0)
        left = np.where(ok, x, left)
    return left, right


def vertical_profile(view: View, median_px: int = 5, blob: np.ndarray | None = None) -> Profile:
    """Half-profile of a vertical view (front: X half-width, right: Y half-depth) against Z."""
    if blob is None:
        blob = product_blob(view)
    up = -view.down
    if abs(up[2]) < 0.99:
        raise MeasureError(f"the '{view.name}' view is not a vertical view (its image 'up' is {up.tolist()})")
    s = view.mm_per_px
    rows = np.flatnonzero(blob.any(axis=1))
    sub = blob[rows]
    w = blob.shape[1]
    jl = np.argmax(sub, axis=1)
    jr = w - 1 - np.argmax(sub[:, ::-1], axis=1)
    left, right = _subpixel_edges(blob, rows, jl, jr)
    u0 = float(view.origin_mm @ view.right)
    z = float(view.origin_mm @ up) - rows * s * float(view.down @ view.down)
    order = np.argsort(z)
    z, left, right, rows = z[order], left[order], right[order], rows[order]
    xl, xr = u0 + left * s, u0 + right * s
    raw = (xr - xl) / 2
    half = median_filter(raw, size=max(1, int(median_px)), mode="nearest") if median_px > 1 else raw.copy()
    return Profile(view.name, z, half, raw, (xl + xr) / 2, xl, xr, float(z[0] - s / 2), float(z[-1] + s / 2), s, rows)


def top_radial(view: View, angles: np.ndarray, blob: np.ndarray | None = None, centre_xy=(0.0, 0.0)) -> np.ndarray:
    """Outline radius (mm) of a top view along rays from ``centre_xy`` (product X, Y) at ``angles``
    (radians from +X toward +Y): the outermost 0.5 crossing of the blurred mask on each ray."""
    if blob is None:
        blob = product_blob(view)
    g = cv2.GaussianBlur(blob.astype(np.float32), (0, 0), EDGE_SIGMA_PX)
    s = view.mm_per_px
    c = view.pixel_of(np.array([[centre_xy[0], centre_xy[1], 0.0]]))[0]
    rmax = np.hypot(*g.shape) / 2 + abs(c).max()
    r = np.arange(0.0, rmax, 0.25)
    d = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], 1)
    dpx = np.stack([d @ view.right, d @ view.down], 1)  # per unit mm -> px offsets per mm / s
    cols = c[0] + dpx[:, 0:1] * r[None, :]
    rows = c[1] + dpx[:, 1:2] * r[None, :]
    v = map_coordinates(g, [rows.ravel(), cols.ravel()], order=1, mode="constant", cval=0.0).reshape(cols.shape)
    inside = v >= 0.5
    last = inside.shape[1] - 1 - np.argmax(inside[:, ::-1], axis=1)
    last = np.minimum(last, len(r) - 2)
    ray = np.arange(len(angles))
    a, b = v[ray, last], v[ray, last + 1]
    frac = (a - 0.5) / np.maximum(a - b, 1e-9)
    out = (r[last] + np.clip(frac, 0, 1) * 0.25) * s
    out[~inside.any(axis=1)] = 0.0
    return out
