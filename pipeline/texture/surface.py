"""Texel -> surface: where on the model each texel of the texture lies.

The mesh's UV triangles are rasterised into the texture (`pipeline.views.raster`: a texel is
covered by a triangle when its centre lies inside it); each covered texel gets its face, its
barycentric coordinates there, and from them its 3D point and normal. Texel (row r, column c)
of an S x S texture has its centre at ``u = (c + 0.5) / S``, ``v = 1 - (r + 0.5) / S`` (v up,
trimesh's and OBJ's convention; the GLB export flips it as glTF wants).

Normals are the renderer's: smooth across the mesh's edges (the vertex normal, the normals of the
faces that meet at the point weighted by their angles there, whatever UV seam splits it),
creased where a face bends more than `CREASE_DEG` from it (a box's edges).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh

from pipeline.texture.errors import TextureError
from pipeline.views.raster import rasterize

#: Corners of faces bent more than this from the smooth vertex normal keep the face normal, deg.
CREASE_DEG = 35.0


@dataclass
class TexelSurface:
    """The texels of an S x S texture that lie on the model (n of them)."""

    size: int
    rows: np.ndarray
    """(n,) int: texel rows (top row 0)."""
    cols: np.ndarray
    """(n,) int."""
    points: np.ndarray
    """(n, 3) float: product frame, mm."""
    normals: np.ndarray
    """(n, 3) float: unit, outward."""
    faces: np.ndarray
    """(n,) int: the mesh face each texel lies on."""

    @property
    def on_model(self) -> np.ndarray:
        """(S, S) bool: the texels on the model."""
        m = np.zeros((self.size, self.size), bool)
        m[self.rows, self.cols] = True
        return m


def uv_of(mesh: trimesh.Trimesh) -> np.ndarray:
    """(v, 2) texture coordinates of ``mesh``; `TextureError` where it has none."""
    uv = getattr(mesh.visual, "uv", None)
    if uv is None or len(uv) != len(mesh.vertices):
        raise TextureError("the mesh has no texture coordinates (visual.uv, one per vertex): lay it out first "
                           "(pipeline.texture.atlas.chart_atlas)")
    uv = np.asarray(uv, float)
    if not np.all(np.isfinite(uv)) or uv.min() < -1e-6 or uv.max() > 1 + 1e-6:
        raise TextureError(f"the mesh's texture coordinates span [{uv.min():.3g}, {uv.max():.3g}], expected [0, 1]")
    return uv


def corner_normals(mesh: trimesh.Trimesh) -> np.ndarray:
    """(f, 3, 3) unit normal at each face corner: the smooth normal of the point (over every face
    that meets there, across UV seams), or the face's own where it bends more than CREASE_DEG."""
    V = np.asarray(mesh.vertices, float)
    F = np.asarray(mesh.faces, np.int64)
    _, weld = np.unique(np.round(V, 5), axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    cross = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    fn = cross / np.maximum(np.linalg.norm(cross, axis=1, keepdims=True), 1e-300)
    acc = np.zeros((int(weld.max()) + 1, 3))
    for k in range(3):  # each face's normal weighted by its angle at the corner (a box's corner: flat faces)
        e1 = V[F[:, (k + 1) % 3]] - V[F[:, k]]
        e2 = V[F[:, (k + 2) % 3]] - V[F[:, k]]
        cosang = np.einsum("ij,ij->i", e1, e2) / np.maximum(np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-300)
        np.add.at(acc, weld[F[:, k]], fn * np.arccos(np.clip(cosang, -1.0, 1.0))[:, None])
    vn = acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-300)
    corner = vn[weld[F]]  # (f, 3, 3)
    keep = np.einsum("fij,fj->fi", corner, fn) >= math.cos(math.radians(CREASE_DEG))
    return np.where(keep[..., None], corner, fn[:, None, :])


def texel_surface(mesh: trimesh.Trimesh, size: int) -> TexelSurface:
    """The texels of an S x S texture (``size``) on ``mesh`` (product frame, with ``visual.uv``)."""
    uv = uv_of(mesh)
    F = np.asarray(mesh.faces, np.int64)
    if len(F) == 0:
        raise TextureError("the mesh has no triangles to texture")
    xy = np.column_stack([uv[:, 0] * size - 0.5, (1.0 - uv[:, 1]) * size - 0.5])
    _, fid = rasterize(xy, np.zeros(len(xy)), F, (size, size))
    rows, cols = np.nonzero(fid >= 0)
    face = fid[rows, cols]
    if len(face) == 0:
        raise TextureError(f"no texel of a {size} x {size} texture lies on the mesh's UV triangles")
    a, b, c = (xy[F[face, k]] for k in range(3))
    p = np.column_stack([cols, rows]).astype(float)
    e1, e2, d = b - a, c - a, p - a
    den = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    w1 = (d[:, 0] * e2[:, 1] - d[:, 1] * e2[:, 0]) / den
    w2 = (e1[:, 0] * d[:, 1] - e1[:, 1] * d[:, 0]) / den
    bary = np.clip(np.column_stack([1.0 - w1 - w2, w1, w2]), 0.0, 1.0)
    bary /= bary.sum(axis=1, keepdims=True)
    V = np.asarray(mesh.vertices, float)
    points = np.einsum("nk,nkj->nj", bary, V[F[face]])
    normals = np.einsum("nk,nkj->nj", bary, corner_normals(mesh)[face])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return TexelSurface(size, rows.astype(np.int64), cols.astype(np.int64), points, normals, face)
