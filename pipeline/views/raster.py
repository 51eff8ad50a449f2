"""A triangle rasteriser with a depth buffer (orthographic or already projected vertices).

A pixel (i, j) is covered by a triangle when its centre (x = j, y = i) lies inside the
triangle's projection; the nearest covering triangle wins (the first one on a tie). Depth is
interpolated linearly in image space (exact for orthographic projection).

The kernel is compiled with numba (a dependency of the CAD kernel; compiled once, cached
beside this file); without numba a vectorised numpy version with the same rule runs instead.
"""
from __future__ import annotations

import numpy as np

try:  # pragma: no branch
    import numba
except ImportError:  # pragma: no cover
    numba = None


def rasterize(
    xy: np.ndarray, depth: np.ndarray, faces: np.ndarray, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Rasterise triangles.

    xy : (n, 2) float vertex positions in pixel coordinates (x right, y down, centres at integers).
    depth : (n,) float vertex depth (smaller is nearer).
    faces : (m, 3) int.
    shape : (h, w) of the image.
    Returns (depth image (h, w) float64, inf where empty; face index image (h, w) int64, -1 where empty).
    """
    h, w = (int(shape[0]), int(shape[1]))
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    if faces.size == 0:
        return np.full((h, w), np.inf), np.full((h, w), -1, np.int64)
    xy = np.ascontiguousarray(xy, np.float64)
    depth = np.ascontiguousarray(depth, np.float64)
    if _kernel is not None:
        zbuf = np.full((h, w), np.inf)
        fid = np.full((h, w), -1, np.int64)
        _kernel(xy, depth, np.ascontiguousarray(faces), zbuf, fid)
        return zbuf, fid
    return _rasterize_numpy(xy, depth, faces, (h, w))


def coverage(xy: np.ndarray, faces: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(h, w) bool: pixels whose centre lies inside any projected triangle."""
    _, fid = rasterize(xy, np.zeros(len(xy)), faces, shape)
    return fid >= 0


# ------------------------------------------------------------------ compiled kernel

def _raster_loop(xy, tz, faces, zbuf, fid):  # pragma: no cover (compiled)
    h, w = zbuf.shape
    for f in range(faces.shape[0]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        ax, ay = xy[i0, 0], xy[i0, 1]
        bx, by = xy[i1, 0], xy[i1, 1]
        cx, cy = xy[i2, 0], xy[i2, 1]
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if abs(area) <= 1e-12:
            continue
        x0 = max(int(np.ceil(min(ax, bx, cx))), 0)
        x1 = min(int(np.floor(max(ax, bx, cx))), w - 1)
        y0 = max(int(np.ceil(min(ay, by, cy))), 0)
        y1 = min(int(np.floor(max(ay, by, cy))), h - 1)
        if x1 < x0 or y1 < y0:
            continue
        za, zb, zc = tz[i0], tz[i1], tz[i2]
        for py in range(y0, y1 + 1):
            for px in range(x0, x1 + 1):
                w0 = ((cx - bx) * (py - by) - (cy - by) * (px - bx)) / area
                w1 = ((ax - cx) * (py - cy) - (ay - cy) * (px - cx)) / area
                w2 = 1.0 - w0 - w1
                if w0 >= -1e-9 and w1 >= -1e-9 and w2 >= -1e-9:
                    z = w0 * za + w1 * zb + w2 * zc
                    if z < zbuf[py, px]:
                        zbuf[py, px] = z
                        fid[py, px] = f


def _compile():
    if numba is None:  # pragma: no cover
        return None
    try:
        return numba.njit(cache=True, nogil=True)(_raster_loop)
    except RuntimeError:  # no writable cache folder: compile in memory on first use
        return numba.njit(nogil=True)(_raster_loop)


_kernel = _compile()


# ------------------------------------------------------------------ numpy fallback

def _rasterize_numpy(xy, depth, faces, shape):
    h, w = shape
    zbuf = np.full(h * w, np.inf)
    fid = np.full(h * w, -1, np.int64)
    tri = xy[faces]  # (m, 3, 2)
    tz = depth[faces]  # (m, 3)
    x0 = np.ceil(tri[:, :, 0].min(axis=1)).astype(np.int64)
    x1 = np.floor(tri[:, :, 0].max(axis=1)).astype(np.int64)
    y0 = np.ceil(tri[:, :, 1].min(axis=1)).astype(np.int64)
    y1 = np.floor(tri[:, :, 1].max(axis=1)).astype(np.int64)
    x0 = np.maximum(x0, 0)
    y0 = np.maximum(y0, 0)
    x1 = np.minimum(x1, w - 1)
    y1 = np.minimum(y1, h - 1)
    ext = np.maximum(x1 - x0, y1 - y0) + 1
    keep = (x1 >= x0) & (y1 >= y0)
    # Signed area; degenerate triangles cover nothing.
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    keep &= np.abs(area) > 1e-12
    size = 1
    remaining = np.flatnonzero(keep)
    big = remaining[ext[remaining] > 16]
    remaining = remaining[ext[remaining] <= 16]
    for f in big:  # large (often long, thin) triangles: their own bounding box each
        _raster_one(f, tri, tz, area, x0, y0, x1, y1, w, zbuf, fid)
    while remaining.size:
        sel = remaining[ext[remaining] <= size]
        remaining = remaining[ext[remaining] > size]
        # Bound the work per batch of triangles.
        for start in range(0, sel.size, max(1, 4_000_000 // (size * size))):
            _raster_batch(sel[start:start + max(1, 4_000_000 // (size * size))], size, tri, tz, area,
                          x0, y0, x1, y1, w, zbuf, fid)
        size *= 2
    return zbuf.reshape(h, w), fid.reshape(h, w)


def _raster_one(f, tri, tz, area, x0, y0, x1, y1, w, zbuf, fid) -> None:
    py, px = np.mgrid[y0[f]:y1[f] + 1, x0[f]:x1[f] + 1]
    t = tri[f]
    a = area[f]
    w0 = ((t[2, 0] - t[1, 0]) * (py - t[1, 1]) - (t[2, 1] - t[1, 1]) * (px - t[1, 0])) / a
    w1 = ((t[0, 0] - t[2, 0]) * (py - t[2, 1]) - (t[0, 1] - t[2, 1]) * (px - t[2, 0])) / a
    w2 = 1.0 - w0 - w1
    inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
    if not inside.any():
        return
    pix = (py * w + px)[inside]
    z = (w0 * tz[f, 0] + w1 * tz[f, 1] + w2 * tz[f, 2])[inside]
    better = z < zbuf[pix]
    zbuf[pix[better]] = z[better]
    fid[pix[better]] = f


def _raster_batch(sel, size, tri, tz, area, x0, y0, x1, y1, w, zbuf, fid) -> None:
    if sel.size == 0:
        return
    off = np.arange(size)
    px = x0[sel, None, None] + off[None, None, :]  # (k, 1, s)
    py = y0[sel, None, None] + off[None, :, None]  # (k, s, 1)
    px, py = np.broadcast_arrays(px, py)
    inb = (px <= x1[sel, None, None]) & (py <= y1[sel, None, None])
    t = tri[sel]
    a = area[sel][:, None, None]

    def edge(i: int, j: int) -> np.ndarray:
        ax, ay = t[:, i, 0][:, None, None], t[:, i, 1][:, None, None]
        bx, by = t[:, j, 0][:, None, None], t[:, j, 1][:, None, None]
        return (bx - ax) * (py - ay) - (by - ay) * (px - ax)

    w0 = edge(1, 2) / a
    w1 = edge(2, 0) / a
    w2 = 1.0 - w0 - w1
    eps = -1e-9
    inside = inb & (w0 >= eps) & (w1 >= eps) & (w2 >= eps)
    if not inside.any():
        return
    t_z = tz[sel]
    zz = w0 * t_z[:, 0, None, None] + w1 * t_z[:, 1, None, None] + w2 * t_z[:, 2, None, None]
    k, iy, ix = np.nonzero(inside)
    pix = py[k, iy, ix] * w + px[k, iy, ix]
    zval = zz[k, iy, ix]
    face = sel[k]
    # Keep the nearest per pixel in this batch, then merge with the buffer.
    order = np.lexsort((zval, pix))
    pix, zval, face = pix[order], zval[order], face[order]
    first = np.ones(pix.size, bool)
    first[1:] = pix[1:] != pix[:-1]
    pix, zval, face = pix[first], zval[first], face[first]
    better = zval < zbuf[pix]
    zbuf[pix[better]] = zval[better]
    fid[pix[better]] = face[better]
