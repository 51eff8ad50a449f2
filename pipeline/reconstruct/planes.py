"""Flat tops: the visual hull's roof clipped at the plane the images agree on.

Every camera of a ring rig looks at a flat top from above it, so the visual hull stands a
roof over the top: its height is the top's radius times the slope of the lowest line of
sight (7 mm over a 80 mm wide top 130 mm below the default rig's low ring). Silhouettes
cannot tell that roof from the product; the images can. A horizontal plane z = H through
the real top maps every point of the top to the same surface texture in every view that
sees it from above; a plane above or below it maps a point to texture shifted by the
parallax ``dz / tan(elevation)``, different in each view.

`find_top_plane` sweeps H down from the hull's highest point (a plane sweep, as in
multi-view stereo, restricted to one family of planes): at each height the points of the
hull's horizontal section (kept a little inside its rim) are projected into the views that
look down on them at a steep angle, their grey levels sampled, and the views' agreement
scored as the mean pairwise correlation of those samples (ZNCC; lighting and exposure
differences between views drop out). The highest height where the views agree well, at a
clear maximum, is the top; `clip_above` cuts the hull's field there. A surface without
texture gives no maximum and nothing is clipped. Checks against over-clipping: the plane
must be supported over an area, and cutting there must not remove any silhouette's top
(the part above H must be a roof every view also sees through the part below it).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.reconstruct.capture import View
from pipeline.reconstruct.hull import FieldGrid, bilinear, project32

STEP_MM = 1.0  # coarse sweep step
FINE_MM = 0.25  # refinement step around the best coarse height


@dataclass
class TopPlane:
    """The result of a plane sweep over the hull's top."""

    found: bool
    height_mm: float | None
    """Height of the top plane above the plate (None when none was found)."""
    hull_top_mm: float
    """The hull's highest point before clipping."""
    score: float
    """Mean pairwise correlation of the views' samples on the plane (1: identical)."""
    points: int
    """Plane points the score was taken over."""
    views: int
    """Views that scored it."""
    reason: str = ""
    """Why no plane was taken, when none was."""
    curve: list[tuple[float, float]] = field(default_factory=list)
    """(height mm, score) of the coarse sweep, highest first."""

    def report(self) -> dict:
        return {
            "found": self.found, "height_mm": None if self.height_mm is None else round(float(self.height_mm), 3),
            "hull_top_mm": round(float(self.hull_top_mm), 3), "clipped_mm": round(float(self.hull_top_mm - self.height_mm), 3) if self.found else 0.0,
            "score": round(float(self.score), 4), "points": self.points, "views": self.views, "reason": self.reason,
        }


def _section_points(grid: FieldGrid, H: float, margin: float) -> np.ndarray:
    """(n, 3) points of the plane z = H at the grid's nodes that lie at least ``margin`` mm
    inside the hull (the field interpolated between the grid's layers)."""
    h = grid.spacing
    kz = (H - grid.origin[2]) / h
    k0 = int(np.floor(kz))
    if k0 < 0 or k0 + 1 >= grid.values.shape[2]:
        return np.zeros((0, 3))
    f = np.float32(kz - k0)
    v = (1 - f) * grid.values[:, :, k0] + f * grid.values[:, :, k0 + 1]
    i, j = np.nonzero(v > margin)
    return np.column_stack([grid.origin[0] + i * h, grid.origin[1] + j * h, np.full(i.size, H)])


def _elevation_deg(view: View, point: np.ndarray) -> float:
    """Elevation of ``view``'s camera seen from ``point``, degrees."""
    d = view.centre - point
    return float(np.degrees(np.arctan2(d[2], np.hypot(d[0], d[1]))))


def _agreement(samples: np.ndarray, min_std: float) -> float:
    """Mean pairwise correlation of the rows of (v, n) ``samples`` (rows with less contrast
    than ``min_std`` left out); -1 when fewer than two rows remain."""
    s = samples - samples.mean(axis=1, keepdims=True)
    sd = np.sqrt((s * s).mean(axis=1))
    ok = sd > min_std
    if ok.sum() < 2:
        return -1.0
    z = s[ok] / sd[ok, None]
    v, n = z.shape
    tot = z.sum(axis=0)
    return float(((tot * tot).sum() - (z * z).sum()) / (v * (v - 1) * n))


def find_top_plane(
    grid: FieldGrid,
    views: list[View],
    images: dict[str, np.ndarray],
    *,
    min_elevation_deg: float = 30.0,
    margin_mm: float = 1.5,
    depth_mm: float = 25.0,
    min_points: int = 80,
    min_score: float = 0.5,
    min_drop: float = 0.02,
    sharpness: float = 4.0,
    sample_views: int = 12,
) -> TopPlane:
    """Sweep horizontal planes down from the hull's top; the highest clear maximum of the
    views' agreement where it is at least ``min_score`` is the product's flat top.

    views : the carved views; those whose camera stands at least ``min_elevation_deg`` above
        the plane points score it (at most ``sample_views`` of them, spread evenly).
    margin_mm : plane points are kept this far inside the hull's section (its rim is where
        the roof meets the walls, and where a bevel or a lip would be).
    depth_mm : how far below the hull's top to look (a roof is lower than the top's radius).
    min_drop, sharpness : 2 mm above and below the maximum the score must be at least
        ``min_drop`` lower and the disagreement (1 - score) ``sharpness`` times larger.
    """
    z_top = _hull_top(grid)
    if z_top is None:
        return TopPlane(False, None, 0.0, 0.0, 0, 0, "empty hull")
    score = _PlaneScore(grid, views, images, min_elevation_deg, margin_mm, min_points, sample_views)
    curve, best = _sweep(score, grid, z_top, depth_mm, min_score)
    report = [(round(h, 2), round(c[0], 4)) for h, c in curve]
    if best is None:
        top = max(range(len(curve)), key=lambda k: curve[k][1][0]) if curve else None
        if top is None:
            return TopPlane(False, None, z_top, -1.0, 0, 0, "the hull is too low to sweep", report)
        s_top, n_top, v_top = curve[top][1]
        return TopPlane(False, None, z_top, s_top, n_top, v_top,
                        f"no plane where the views agree (best correlation {s_top:.2f}, needed {min_score})", report)
    H = _refine_height(score, curve[best][0])
    s, n, nv = score(H)
    # A flat top is a sharp maximum: 2 mm off it the views disagree several times more (a
    # dome or a cone has no height where its whole section agrees much better than nearby).
    side = max(score(H + 2.0)[0], score(H - 2.0)[0])
    if s - side < min_drop or (1.0 - side) < sharpness * (1.0 - s):
        return TopPlane(False, None, z_top, s, n, nv,
                        f"no clear maximum at {H:.2f} mm (correlation {s:.3f}, at most {side:.3f} 2 mm off)", report)
    return TopPlane(True, H, z_top, s, n, nv, "", report)


def _hull_top(grid: FieldGrid) -> float | None:
    """The hull's top as marching cubes places it: the zero crossing above the last inside
    layer (None for an empty hull)."""
    nz = np.nonzero((grid.values > 0).any(axis=(0, 1)))[0]
    if nz.size == 0:
        return None
    z_top = float(grid.origin[2] + nz[-1] * grid.spacing)
    col = grid.values[..., nz[-1]]
    above = grid.values[..., min(nz[-1] + 1, grid.values.shape[2] - 1)]
    i = np.unravel_index(np.argmax(col), col.shape)
    v0, v1 = float(col[i]), float(above[i])
    if v1 < 0 < v0:
        z_top += grid.spacing * v0 / (v0 - v1)
    return z_top


class _PlaneScore:
    """The views' agreement on the plane z = H (`find_top_plane`'s parameters of the same
    names): called with H, (mean pairwise correlation or -1, plane points, views used)."""

    def __init__(self, grid: FieldGrid, views: list[View], images: dict[str, np.ndarray], min_elevation_deg: float,
                 margin_mm: float, min_points: int, sample_views: int) -> None:
        self.grid, self.views, self.images = grid, views, images
        self.min_elevation_deg, self.margin_mm = min_elevation_deg, margin_mm
        self.min_points, self.sample_views = min_points, sample_views
        self.grey: dict[str, np.ndarray] = {}  # view name -> its smoothed grey image

    def sample(self, H: float) -> tuple[np.ndarray | None, int, list[View]]:
        """The steep views' grey levels at the plane's points (a (views, points) array; None
        with too few points or views), the number of points, and those views."""
        pts = _section_points(self.grid, H, self.margin_mm)
        if len(pts) < self.min_points:
            return None, len(pts), []
        c = pts.mean(axis=0)
        steep = [v for v in self.views if _elevation_deg(v, c) >= self.min_elevation_deg]
        if len(steep) > self.sample_views:
            steep = [steep[k] for k in np.round(np.linspace(0, len(steep) - 1, self.sample_views)).astype(int)]
        if len(steep) < 3:
            return None, len(pts), steep
        rows = []
        P = np.ascontiguousarray(pts, dtype=np.float32)
        for v in steep:
            g = self.grey.get(v.name)
            if g is None:
                g = self.grey[v.name] = cv2.GaussianBlur(cv2.cvtColor(self.images[v.name], cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), 0.8)
            uv, _ = project32(v, P)
            rows.append(bilinear(g, uv, -1.0))  # any number of points (a large top holds tens of thousands)
        return np.array(rows), len(pts), steep

    def __call__(self, H: float) -> tuple[float, int, int]:
        S, n, used = self.sample(H)
        if S is None:
            return -1.0, n, len(used)
        return _agreement(S, 1.5), n, len(used)


def _sweep(score: _PlaneScore, grid: FieldGrid, z_top: float, depth_mm: float,
           min_score: float) -> tuple[list[tuple[float, tuple[float, int, int]]], int | None]:
    """The coarse sweep down from the top, until the score has fallen well below a maximum
    above the bar (the first such maximum is the top; a lower one would be a step or a
    shoulder): ((height, score) per step, highest first; the index of that maximum or None)."""
    curve: list[tuple[float, tuple[float, int, int]]] = []
    H = z_top - STEP_MM / 2
    best = None
    while H > z_top - depth_mm and H > grid.origin[2] + grid.spacing:
        curve.append((H, score(H)))
        k = len(curve) - 1
        if best is None and k >= 1 and curve[k - 1][1][0] >= min_score and curve[k - 1][1][0] >= curve[k][1][0] \
                and (k < 2 or curve[k - 1][1][0] >= curve[k - 2][1][0]):
            best = k - 1
        if best is not None and curve[k][1][0] < curve[best][1][0] - 0.25:
            break
        H -= STEP_MM
    return curve, best


def _refine_height(score: _PlaneScore, Hc: float) -> float:
    """The height of the best score around the coarse maximum ``Hc`` (steps of `FINE_MM`),
    then the vertex of a parabola through the best three."""
    fine_h = np.arange(Hc + STEP_MM, Hc - STEP_MM - 1e-9, -FINE_MM)
    fine = np.array([score(h)[0] for h in fine_h])
    j = int(np.argmax(fine))
    H = float(fine_h[j])
    if 0 < j < len(fine) - 1:
        a, b, c = fine[j - 1], fine[j], fine[j + 1]  # at H + FINE_MM, H, H - FINE_MM
        den = a - 2 * b + c
        if den < 0:
            H -= FINE_MM * 0.5 * (a - c) / den
    return H


CLIP_SLAB_MM = 20.0
"""How far under a cut `clip_loss_mm` takes the kept hull's nodes from, mm."""


def clip_loss_mm(grid: FieldGrid, views: list[View], height: float, *, check_views: int = 8,
                 max_elevation_deg: float = 50.0, slab_mm: float = CLIP_SLAB_MM) -> float:
    """How much of a silhouette clipping the hull at z = ``height`` would remove, mm.

    For the views that see the top from lowest (a flat top's rim is their silhouette's upper
    edge), the hull's part above the plane is projected against the silhouette of its part
    below it (grid nodes within ``slab_mm`` under the plane, splatted to cover the pixels
    between them). A roof projects inside that silhouette in every view; a real part of the
    product (a can's rim around a sunken lid, the tip of a cone) sticks out of it. Returns
    the 99th percentile over the removed nodes and the checked views of their distance
    outside, in mm at their depth (0: nothing a view sees is lost).
    """
    idx = np.argwhere(grid.values > 0)
    if idx.size == 0:
        return 0.0
    X = (grid.origin + idx * grid.spacing).astype(np.float32)
    return _clip_loss(X, grid.spacing, views, height, check_views, max_elevation_deg, slab_mm)


def _clip_loss(X: np.ndarray, h: float, views: list[View], height: float, check_views: int = 8,
               max_elevation_deg: float = 50.0, slab_mm: float = CLIP_SLAB_MM) -> float:
    """`clip_loss_mm` of the hull's inside nodes ``X`` (n, 3) of grid step ``h``."""
    removed = X[X[:, 2] > height]
    kept = X[(X[:, 2] <= height) & (X[:, 2] > height - slab_mm)]
    if len(removed) == 0 or len(kept) == 0:
        return 0.0
    top = removed.mean(axis=0)
    low = sorted((v for v in views if _elevation_deg(v, top) < max_elevation_deg), key=lambda v: _elevation_deg(v, top))
    if len(low) > check_views:
        low = [low[k] for k in np.round(np.linspace(0, len(low) - 1, check_views)).astype(int)]
    out = []
    for v in low:
        uk, zk = project32(v, np.ascontiguousarray(kept))
        ur, zr = project32(v, np.ascontiguousarray(removed))
        if not (np.all(np.isfinite(uk)) and np.all(np.isfinite(ur))):
            continue
        lo = np.floor(np.minimum(uk.min(0), ur.min(0))).astype(int) - 4
        hi = np.ceil(np.maximum(uk.max(0), ur.max(0))).astype(int) + 4
        if np.any(hi - lo > 8000):
            continue
        sil = np.zeros((hi[1] - lo[1] + 1, hi[0] - lo[0] + 1), np.uint8)
        ik = np.round(uk - lo).astype(int)
        sil[ik[:, 1], ik[:, 0]] = 1
        # Nodes are one grid step apart: close the gaps between their projections.
        r = int(np.ceil(h * v.focal / float(np.median(zk))))
        if r > 0:
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
            sil = cv2.morphologyEx(cv2.dilate(sil, k), cv2.MORPH_ERODE, k, iterations=1)
            sil = cv2.dilate(sil, np.ones((3, 3), np.uint8))
        dist = cv2.distanceTransform(1 - sil, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        ir = np.round(ur - lo).astype(int)
        out.append(dist[ir[:, 1], ir[:, 0]] * zr / v.focal)
    if not out:
        return 0.0
    return float(np.percentile(np.concatenate(out), 99))


def silhouette_top(grid: FieldGrid, views: list[View], span_mm: float = 16.0, tol_mm: float = 0.1) -> tuple[float, float]:
    """(height, loss): the lowest cut of the hull that no low view's silhouette notices, from the
    silhouettes alone (a plain or finely printed flat top gives the plane sweep nothing to agree on).

    A roof over a flat top is hidden behind the product in every view (`clip_loss_mm` is 0 for a
    cut anywhere in it), a cut into the product shows in the low views at once (their silhouettes'
    upper edge is the top's rim). The grid's node layers from the hull's top down to ``span_mm``
    below it are searched by bisection (the loss only grows downwards) for the lowest layer whose
    cut loses at most ``tol_mm``; the cut returned is one grid step above it, so that what is cut
    lies wholly above the nodes that the silhouettes need (the roof left is under one step). The
    hull's top itself (nothing cut) when even the first layer down is noticed."""
    h = grid.spacing
    slab = CLIP_SLAB_MM  # the kept nodes under a cut that its silhouettes are drawn from
    occupied = np.flatnonzero((grid.values > 0).any(axis=(0, 1)))
    if occupied.size == 0:
        return float(grid.origin[2]), 0.0
    k_top = int(occupied.max())
    k_lo = max(int(occupied.min()), k_top - int(np.ceil(span_mm / h)))
    k0 = max(0, k_lo - int(np.ceil(slab / h)) - 1)
    # the nodes any cut searched here can split, every second one across (a quarter of the cost;
    # the splats cover two steps), every layer up
    idx = np.argwhere(grid.values[::2, ::2, k0:] > 0) * np.array([2, 2, 1]) + np.array([0, 0, k0])
    X = (grid.origin + idx * h).astype(np.float32)

    def z(k: int) -> float:
        return float(grid.origin[2] + k * h)

    def loss(k: int) -> float:
        return _clip_loss(X, 2 * h, views, z(k), slab_mm=slab)

    # invariant: cutting at layer `good` is unnoticed, at layer `bad` noticed
    good, bad, at_good = k_top, k_lo - 1, 0.0
    first = loss(k_lo)
    if first <= tol_mm:
        good, at_good = k_lo, first
    else:
        bad = k_lo
        while good - bad > 1:
            mid = (good + bad) // 2
            lm = loss(mid)
            if lm <= tol_mm:
                good, at_good = mid, lm
            else:
                bad = mid
    return min(z(good) + h, z(k_top)), at_good


def clip_above(grid: FieldGrid, height: float) -> FieldGrid:
    """``grid`` with everything above z = ``height`` cut off (the field's minimum with the
    signed distance to the plane, positive below it)."""
    k = np.arange(grid.values.shape[2], dtype=np.float32)
    z = grid.origin[2] + k * grid.spacing
    plane = (np.float32(height) - z.astype(np.float32))[None, None, :]
    return FieldGrid(values=np.minimum(grid.values, plane), origin=grid.origin, spacing=grid.spacing, evaluated=grid.evaluated)
