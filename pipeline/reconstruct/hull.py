"""Visual hull as a signed distance field, carved coarse to fine, meshed by marching cubes.

The field at a rig-frame point X is the minimum over views of the signed distance from X's
projection to that view's silhouette boundary, converted from pixels to millimetres at X's
depth (positive inside every silhouette), and of the height above the plate (z). Its zero
level set is the visual hull; marching cubes on it places the surface to a fraction of a
voxel, where marching cubes on binary occupancy would be off by up to half a voxel.

The field is evaluated on a coarse grid over the whole plate first, then on grids of half
the spacing restricted to the bounding box of what survived and, inside it, to the band
of points near the surface; elsewhere the sign of the coarser level is kept.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh
from scipy import ndimage, special
from skimage import measure

from pipeline.errors import ReconstructionError
from pipeline.reconstruct.capture import View

OUTSIDE_PX = -1.0e4  # signed distance given to points that project outside a view's distance box (or image)


SUBPIXEL_SIGMA = 1.0  # px, smoothing of the silhouette for its sub-pixel boundary


PARALLEL_POINTS = 20000  # field evaluations of at least this many points run on two threads

CROP_MARGIN_PX = 96  # distance maps are computed in the silhouette's box plus this margin


def signed_distance_px(mask: np.ndarray, subpixel: bool = True, margin: int | None = CROP_MARGIN_PX,
                       coverage=None) -> np.ndarray:
    """(h, w) bool silhouette -> (h, w) float32 signed distance to its boundary, pixels.

    Positive inside. The boundary lies on the pixel edges between product and background
    pixels, so adjacent inside/outside pixels get +0.5 / -0.5. Farther than ``margin`` from
    the silhouette's box the value is ``-margin`` (see `signed_distance_box`).
    """
    box, x0, y0 = signed_distance_box(mask, subpixel, margin, coverage)
    if box.shape == mask.shape:
        return box
    out = np.full(mask.shape, -float(margin), np.float32)  # margin is set: the box is smaller
    out[y0:y0 + box.shape[0], x0:x0 + box.shape[1]] = box
    return out


def signed_distance_box(mask: np.ndarray, subpixel: bool = True, margin: int | None = CROP_MARGIN_PX,
                        coverage=None) -> tuple[np.ndarray, int, int]:
    """The signed distance of `signed_distance_px` in the silhouette's box plus ``margin``
    pixels only: ((bh, bw) float32, x0, y0), the box's top-left pixel in the image. Beyond
    the margin the exact distance does not matter (the carving field is clamped to a few
    voxels); the values are clipped at ``-margin``. An empty mask gives the whole image at
    -1000.

    coverage : a `pipeline.reconstruct.segment.BoundaryCoverage` of ``mask`` (rows, cols,
        share), or None. Its shares replace the mask's 0/1 at those pixels before the
        sub-pixel smoothing, so the boundary follows the image's own edge within each pixel.
    """
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    if not m.any():
        return np.full(m.shape, -1.0e3, np.float32), 0, 0
    y0, x0 = 0, 0
    if margin is not None:
        ys, xs = np.nonzero(m.any(axis=1))[0], np.nonzero(m.any(axis=0))[0]
        y0, y1 = max(0, ys[0] - margin), min(m.shape[0], ys[-1] + margin + 1)
        x0, x1 = max(0, xs[0] - margin), min(m.shape[1], xs[-1] + margin + 1)
        m = np.ascontiguousarray(m[y0:y1, x0:x1])
    din = cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    dout = cv2.distanceTransform(1 - m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    sd = np.where(m > 0, din - 0.5, -(dout - 0.5)).astype(np.float32)
    if subpixel:
        # A binary mask's boundary is a staircase up to half a pixel off the true outline,
        # and the minimum over many views picks the worst step. Near the boundary use the
        # distance to the half level of the Gaussian-smoothed mask: for a straight edge
        # the smoothed value is Phi(d / sigma), so d = sigma * Phi^-1(value).
        # With the product's measured share of the boundary pixels (a matte), that share
        # replaces the pixel's 0/1 first: the smoothed value then crosses one half where the
        # image's edge lies, not on the staircase.
        src = m.astype(np.float32)
        if coverage is not None and len(coverage.rows):
            r, c = coverage.rows - y0, coverage.cols - x0
            ok = (r >= 0) & (r < src.shape[0]) & (c >= 0) & (c < src.shape[1])
            src[r[ok], c[ok]] = coverage.share[ok]
        g = cv2.GaussianBlur(src, (0, 0), SUBPIXEL_SIGMA)
        near = np.abs(sd) < 2.0
        gn = np.clip(g[near], 1e-3, 1 - 1e-3)
        sd[near] = SUBPIXEL_SIGMA * special.ndtri(gn)
    if margin is not None:
        np.maximum(sd, -float(margin), out=sd)
    return sd, int(x0), int(y0)


def bilinear(img: np.ndarray, uv: np.ndarray, outside: float) -> np.ndarray:
    """Sample (h, w) float32 ``img`` at (n, 2) pixel coordinates (x, y); ``outside`` beyond the image."""
    n = len(uv)
    cols = 4096
    rows = max(1, -(-n // cols))
    m = np.zeros((rows * cols, 2), np.float32)
    m[:n] = uv
    m[~np.isfinite(m)] = -1.0e6
    out = cv2.remap(img, m.reshape(rows, cols, 2), None, cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=outside)
    out = out.ravel()[:n]
    # remap blends the border value in over the outermost half pixel; treat it as outside.
    h, w = img.shape
    bad = ~((uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1))
    out[bad] = outside
    return out


def project32(view: View, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fast float32 projection of (n, 3) contiguous rig-frame points: ((n, 2) pixels, (n,) depth)."""
    k1, k2, p1, p2, k3 = (float(c) for c in view.dist[:5])
    if not (k1 or k2 or p1 or p2 or k3):
        # One pass of OpenCV's affine transform gives (u w, v w, w) for every point.
        P = (view.K @ np.column_stack([view.R, view.t])).astype(np.float32)
        uvw = cv2.transform(X.reshape(-1, 1, 3), P).reshape(-1, 3)
        z = np.ascontiguousarray(uvw[:, 2])
        z[~(z > 1e-6)] = np.nan
        uv = uvw[:, :2] / z[:, None]
        return uv, z
    X = np.ascontiguousarray(X.T)
    R = view.R.astype(np.float32)
    t = view.t.astype(np.float32)
    X0, X1, X2 = X[0], X[1], X[2]
    # Column by column: numpy's matmul is slow for (n, 3) float32 by (3, 3).
    xc = X0 * R[0, 0] + X1 * R[0, 1] + X2 * R[0, 2] + t[0]
    yc = X0 * R[1, 0] + X1 * R[1, 1] + X2 * R[1, 2] + t[1]
    z = X0 * R[2, 0] + X1 * R[2, 1] + X2 * R[2, 2] + t[2]
    z[~(z > 1e-6)] = np.nan
    iz = np.float32(1.0) / z
    x = xc * iz
    y = yc * iz
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    x, y = (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)
    K = view.K
    uv = np.empty((X.shape[1], 2), np.float32)
    uv[:, 0] = K[0, 0] * x + K[0, 1] * y + K[0, 2]
    uv[:, 1] = K[1, 1] * y + K[1, 2]
    return uv, z


def edges_cut_off(mask: np.ndarray) -> tuple[bool, bool, bool, bool]:
    """Whether silhouette ``mask`` touches its image's (left, right, top, bottom) edge."""
    m = np.asarray(mask, bool)
    return bool(m[:, 0].any()), bool(m[:, -1].any()), bool(m[0].any()), bool(m[-1].any())


def _beyond_cut_edges(uv: np.ndarray, cut: tuple[bool, bool, bool, bool], size: tuple[int, int]) -> np.ndarray:
    """Points (image pixels) beyond an image edge that the silhouette runs off."""
    w, h = size
    u, v = uv[:, 0], uv[:, 1]
    out = np.zeros(len(uv), bool)
    for flag, sel in zip(cut, (u < -0.5, u > w - 0.5, v < -0.5, v > h - 0.5)):
        if flag:
            out |= sel
    return out


@dataclass
class SilhouetteField:
    """The visual-hull signed distance field of a set of calibrated silhouettes."""

    views: list[View]
    sdf_px: list[np.ndarray]
    """Per view float32 signed distance to the silhouette boundary, pixels, in the
    silhouette's box (`signed_distance_box`)."""
    offsets: list[tuple[int, int]]
    """Per view (x0, y0): the image pixel of ``sdf_px[i][0, 0]``."""
    misses: int = 0
    """Views a point may fall outside of and still count as inside (0: the exact visual hull;
    1 or 2 tolerate a silhouette that lost part of the product)."""
    cut_off: list[tuple[bool, bool, bool, bool]] | None = None
    """Per view, whether its silhouette runs off the image's (left, right, top, bottom) edge: the
    product goes on beyond that edge, so a point projecting beyond it is not carved by that view
    (the view has no evidence there; the others decide)."""
    image_sizes: list[tuple[int, int]] | None = None
    """Per view (width, height) of its image, pixels (with ``cut_off``)."""

    @classmethod
    def from_masks(cls, views: list[View], masks: list[np.ndarray], misses: int = 0,
                   coverage: list | None = None) -> "SilhouetteField":
        """coverage : per view a `BoundaryCoverage` of its mask, or None (see `signed_distance_box`)."""
        from concurrent.futures import ThreadPoolExecutor

        covs = coverage if coverage is not None else [None] * len(masks)
        with ThreadPoolExecutor(max_workers=2) as pool:  # OpenCV's distance transforms, side by side
            boxes = list(pool.map(lambda mc: signed_distance_box(mc[0], True, CROP_MARGIN_PX, mc[1]), zip(masks, covs)))
        cut = [edges_cut_off(m) for m in masks]
        return cls(views=list(views), sdf_px=[b[0] for b in boxes], offsets=[(b[1], b[2]) for b in boxes], misses=misses,
                   cut_off=cut, image_sizes=[(m.shape[1], m.shape[0]) for m in masks])

    def evaluate(self, X: np.ndarray, clamp: float) -> np.ndarray:
        """(n, 3) rig-frame points, mm -> (n,) float32 field in mm, clamped to [-clamp, clamp].

        Many points are split in two halves evaluated side by side (the projections and
        image lookups run in OpenCV and numpy, which release the interpreter lock)."""
        X = np.asarray(X, dtype=np.float32)
        if len(X) >= PARALLEL_POINTS:
            from concurrent.futures import ThreadPoolExecutor

            half = len(X) // 2
            with ThreadPoolExecutor(max_workers=2) as pool:
                parts = list(pool.map(lambda P: self._evaluate(P, clamp), (X[:half], X[half:])))
            return np.concatenate(parts)
        return self._evaluate(X, clamp)

    def _evaluate(self, X: np.ndarray, clamp: float) -> np.ndarray:
        k = self.misses + 1
        n = len(X)
        # The k smallest per-view values, sorted (row 0 smallest); the field is the k-th.
        # Points already outside by more than the clamp are dropped from the working set.
        low = np.full((k, n), -clamp, np.float32)
        idx = np.flatnonzero(X[:, 2] > -clamp)
        Xt = np.ascontiguousarray(X[idx])  # (m, 3)
        La = np.full((k, idx.size), clamp, np.float32)
        cuts = self.cut_off or [None] * len(self.views)
        sizes = self.image_sizes or [None] * len(self.views)
        for view, sd, (x0, y0), cut, size in zip(self.views, self.sdf_px, self.offsets, cuts, sizes):
            if idx.size == 0:
                break
            uv, z = project32(view, Xt)
            beyond = _beyond_cut_edges(uv, cut, size) if cut is not None and any(cut) else None
            if x0 or y0:
                uv -= np.array([x0, y0], np.float32)
            # Beyond the box (and the image) a point is outside the silhouette...
            s = bilinear(sd, uv, OUTSIDE_PX)
            mm = s * (z * np.float32(1.0 / view.focal))
            mm[~(z > 0)] = -clamp
            if beyond is not None:  # ...unless the product runs off the image there
                mm[beyond & (z > 0)] = clamp
            for r in range(k):  # insert mm into the sorted column
                lo = np.minimum(La[r], mm)
                np.maximum(La[r], mm, out=mm)
                La[r] = lo
            keep = La[k - 1] > -clamp
            if keep.sum() < 0.9 * keep.size:
                idx, Xt, La = idx[keep], np.ascontiguousarray(Xt[keep]), np.ascontiguousarray(La[:, keep])
        low[:, idx] = La
        f = np.minimum(low[k - 1], X[:, 2])  # the plate: nothing below z = 0
        return np.maximum(np.minimum(f, clamp), -clamp)


@dataclass
class FieldGrid:
    """A dense field sampled on a regular grid: ``values[i, j, k]`` at ``origin + (i, j, k) * spacing``."""

    values: np.ndarray
    """(nx, ny, nz) float32, mm; positive inside."""
    origin: np.ndarray
    """(3,) float, mm: the position of values[0, 0, 0]."""
    spacing: float
    """Grid step, mm."""
    evaluated: int = 0
    """Number of field evaluations made to build it (all levels)."""

    def points(self, idx: np.ndarray) -> np.ndarray:
        return self.origin + idx * self.spacing


def _grid_points(origin: np.ndarray, shape: tuple[int, int, int], h: float, flat_idx: np.ndarray | None = None) -> np.ndarray:
    if flat_idx is None:
        idx = np.indices(shape, dtype=np.float32).reshape(3, -1).T
    else:
        idx = np.stack(np.unravel_index(flat_idx, shape), axis=1).astype(np.float32)
    return origin.astype(np.float32) + idx * np.float32(h)


def carve_field(
    field: SilhouetteField,
    bounds: tuple[np.ndarray, np.ndarray],
    voxel: float,
    coarse: float = 8.0,
) -> FieldGrid:
    """Evaluate the visual-hull field coarse to fine down to ``voxel`` mm.

    bounds : ((3,), (3,)) rig-frame box that holds the product, mm (e.g. the plate cylinder's box).
    Raises `ReconstructionError` when nothing survives carving.
    """
    lo = np.asarray(bounds[0], float)
    hi = np.asarray(bounds[1], float)
    levels = [voxel]
    while levels[-1] * 2 <= coarse:
        levels.append(levels[-1] * 2)
    levels = levels[::-1]
    h = levels[0]
    shape = tuple(int(np.ceil((hi[i] - lo[i]) / h)) + 1 for i in range(3))
    origin = lo.copy()
    vals = field.evaluate(_grid_points(origin, shape, h), clamp=2 * h).reshape(shape)
    n_eval = vals.size
    for h_new in levels[1:]:
        hp = h
        # Crop to the box of what may be product, with a margin of two coarse voxels.
        inside = vals > -1.5 * hp
        if not inside.any():
            break
        nz = np.nonzero(inside)
        i0 = np.maximum([a.min() - 2 for a in nz], 0)
        i1 = np.minimum([a.max() + 3 for a in nz], vals.shape)
        vals = vals[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]]
        origin = origin + i0 * hp
        # A new point lies within half a coarse step (per axis) of the coarse point it maps
        # to, and the field is about 1-Lipschitz: this band holds every point near the surface.
        near = np.abs(vals) < 1.45 * hp
        shape = tuple(2 * s - 1 for s in vals.shape)
        ax = [np.arange(s) // 2 for s in shape]
        ix = np.ix_(*ax)
        band = near[ix]
        new = np.where(vals[ix] > 0, np.float32(2 * h_new), np.float32(-2 * h_new))
        flat = np.flatnonzero(band)
        new.ravel()[flat] = field.evaluate(_grid_points(origin, shape, h_new, flat), clamp=2 * h_new)
        n_eval += flat.size
        vals = new
        h = h_new
    if not (vals > 0).any():
        raise ReconstructionError(
            "no product: the silhouettes carve an empty hull, the views do not agree on a product "
            "(check that every image shows it and that rig.json matches the images)"
        )
    return FieldGrid(values=vals, origin=origin, spacing=h, evaluated=n_eval)


def mesh_field(grid: FieldGrid, keep_largest: bool = True) -> trimesh.Trimesh:
    """Marching cubes on the zero level of ``grid``: a watertight mesh, normals outward, mm."""
    h = grid.spacing
    vol = np.pad(grid.values, 1, mode="constant", constant_values=-2 * h)
    band = np.abs(vol) < 2 * h * 0.999
    band = ndimage.binary_dilation(band)
    verts, faces, _, _ = measure.marching_cubes(vol, level=0.0, spacing=(h, h, h), mask=band, allow_degenerate=False)
    verts = verts + grid.origin - h  # undo the padding
    mesh = trimesh.Trimesh(verts, faces[:, ::-1], process=True)
    if keep_largest and mesh.body_count > 1:
        parts = mesh.split(only_watertight=False)
        mesh = max(parts, key=lambda m: abs(m.volume))
    if mesh.volume < 0:
        mesh.invert()
    if not mesh.is_watertight:
        trimesh.repair.fill_holes(mesh)
    return mesh
