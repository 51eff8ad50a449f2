"""The orthographic silhouettes of an archetype's own model, straight from its shape.

Every section of a catalog stack starts on +X at (a, 0) and passes through (0, b), and
neighbouring rings are joined slot by slot, so the front silhouette's half-width at height z
is the linear interpolation of the rings' half-widths a (the side's of the half-depths b):
exact for the model's mesh, and with no rendering. An extruded profile's front silhouette is
the profile itself; a revolved one's is its (radius, z) profile.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from catalog.model import circular_profile
from catalog.shape import ExtrudedProfile, Revolved, Stack, _ring_count


def make_shape(arch, params: Mapping[str, float], rotational: bool = False):
    """The archetype's shape for ``params`` without the catalog's range checks (a fit tries
    values outside them; the final values are validated)."""
    p = dict(params)
    if rotational and arch.circular is not None:
        p = arch.circular(p)
    shape = arch.make(p)
    if rotational and isinstance(shape, Stack):
        shape = circular_profile(shape)
    return shape


def outline_polylines(shape) -> tuple[np.ndarray, np.ndarray, bool]:
    """(front (m, 2) of (x, z), side (k, 2) of (y, z), front_closed) silhouette outlines:
    open right-half polylines bottom to top, or for an extruded profile its closed polygon."""
    if isinstance(shape, Stack):
        f, s = [], []
        for run in shape.runs:
            for z, sec in run.stations:
                a, b = sec.half_extents
                f.append((a, z))
                s.append((b, z))
        return np.asarray(f, float), np.asarray(s, float), False
    if isinstance(shape, Revolved):
        p = np.asarray(shape.profile, float)
        return p, p, False
    if isinstance(shape, ExtrudedProfile):
        p = np.asarray(shape.profile, float)
        zmax = float(p[:, 1].max())
        d = shape.depth / 2
        return p, np.array([[d, float(p[:, 1].min())], [d, zmax]]), True
    raise TypeError(f"no silhouette outline for shape {type(shape).__name__}")


def half_size_at(poly: np.ndarray, zq: np.ndarray, closed: bool = False) -> np.ndarray:
    """Largest x of the outline ``poly`` ((m, 2) of (x, z)) on each horizontal line z = zq;
    0 where the line misses it."""
    P = np.asarray(poly, float)
    if closed:
        P = np.vstack([P, P[:1]])
    p0, p1 = P[:-1], P[1:]
    z0, z1 = p0[:, 1], p1[:, 1]
    dz = z1 - z0
    keep = np.abs(dz) > 1e-12
    p0, p1, z0, dz = p0[keep], p1[keep], z0[keep], dz[keep]
    zq = np.asarray(zq, float)
    t = (zq[:, None] - z0[None, :]) / dz[None, :]
    cover = (t >= 0) & (t <= 1)
    x = p0[None, :, 0] + t * (p1[None, :, 0] - p0[None, :, 0])
    x = np.where(cover, x, -np.inf)
    out = x.max(axis=1) if x.shape[1] else np.full(len(zq), -np.inf)
    return np.where(np.isfinite(out), np.maximum(out, 0.0), 0.0)


def ring_polygons(shape) -> list[np.ndarray]:
    """The (n, 2) XY polygons of every ring of a stack (the top view's outline is their union);
    for an extruded profile its footprint, the rectangle of the profile's width by the depth."""
    if isinstance(shape, ExtrudedProfile):
        x = np.asarray(shape.profile, float)[:, 0]
        h = shape.depth / 2
        return [np.array([[x.min(), -h], [x.max(), -h], [x.max(), h], [x.min(), h]])]
    if not isinstance(shape, Stack):
        return []
    out = []
    for run in shape.runs:
        for _, sec in run.stations:
            out.append(np.asarray(sec.points(_ring_count(sec)), float))
    return out


def support_outline(shape, direction: np.ndarray) -> np.ndarray | None:
    """(m, 2) of (h, z): a stack's silhouette half-size seen across ``direction`` (a unit XY
    vector; the extent of every ring along it, ring by ring up the stack). Rings joined slot by
    slot interpolate between their extents, as `outline_polylines` does for the front and side.
    None for a shape that is not a stack."""
    if not isinstance(shape, Stack):
        return None
    d = np.asarray(direction, float)[:2]
    out = []
    for run in shape.runs:
        for z, sec in run.stations:
            pts = np.asarray(sec.points(_ring_count(sec)), float)
            out.append((float(np.max(pts @ d)), z))
    return np.asarray(out, float)


def polygon_radial(polys: list[np.ndarray], angles: np.ndarray) -> np.ndarray:
    """Outermost distance from the origin along rays at ``angles`` to any of the closed polygons."""
    d = np.stack([np.cos(angles), np.sin(angles)], 1)  # (n, 2)
    best = np.zeros(len(angles))
    for poly in polys:
        p = poly
        e = np.roll(poly, -1, axis=0) - poly  # (m, 2)
        dxe = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # d x e
        pxe = p[None, :, 0] * e[None, :, 1] - p[None, :, 1] * e[None, :, 0]
        pxd = p[None, :, 0] * d[:, None, 1] - p[None, :, 1] * d[:, None, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = pxe / dxe
            sp = pxd / dxe
        ok = (np.abs(dxe) > 1e-12) & (sp >= -1e-9) & (sp <= 1 + 1e-9) & (t > 0)
        t = np.where(ok, t, 0.0)
        best = np.maximum(best, t.max(axis=1))
    return best


def right_chain(poly: np.ndarray) -> np.ndarray:
    """The right half (x >= 0) of a closed convex profile symmetric about x = 0, bottom to top,
    as an open polyline with z non-decreasing."""
    P = np.asarray(poly, float)
    zmin, zmax = P[:, 1].min(), P[:, 1].max()
    right = P[P[:, 0] >= -1e-9]
    right = right[np.lexsort((-right[:, 0] * np.sign(right[:, 1] - (zmin + zmax) / 2), right[:, 1]))]
    bottom = np.array([[right[right[:, 1] <= zmin + 1e-9, 0].max(), zmin]])
    top_x = right[right[:, 1] >= zmax - 1e-9, 0].max()
    mid = right[(right[:, 1] > zmin + 1e-9) & (right[:, 1] < zmax - 1e-9)]
    return np.vstack([bottom, mid, [[top_x, zmax]]])


def _cumulative(poly: np.ndarray):
    x, z = poly[:, 0], poly[:, 1]
    seg = np.diff(z) * (x[:-1] + x[1:]) / 2
    return np.r_[0.0, np.cumsum(seg)]


def integral_to(poly: np.ndarray, zq: np.ndarray, cum: np.ndarray | None = None) -> np.ndarray:
    """Integral of the half-size over [z0, zq] of a polyline with z non-decreasing."""
    x, z = poly[:, 0], poly[:, 1]
    if cum is None:
        cum = _cumulative(poly)
    zc = np.clip(zq, z[0], z[-1])
    k = np.clip(np.searchsorted(z, zc, side="right") - 1, 0, len(z) - 2)
    dz = z[k + 1] - z[k]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dz > 0, (zc - z[k]) / dz, 0.0)
    xz = x[k] + t * (x[k + 1] - x[k])
    return cum[k] + (zc - z[k]) * (x[k] + xz) / 2


def row_mean_half(poly: np.ndarray, zq: np.ndarray, row_mm: float) -> np.ndarray:
    """Mean half-size of a monotone outline over each pixel row [z - row/2, z + row/2]: the
    model's silhouette as rows see it, continuous in every parameter (steps included)."""
    cum = _cumulative(poly)
    return (integral_to(poly, zq + row_mm / 2, cum) - integral_to(poly, zq - row_mm / 2, cum)) / row_mm
