"""A texture layout for a mesh that has none: box-projection charts packed into one square.

Every triangle joins the chart of the axis direction (+X, -X, +Y, -Y, +Z, -Z) its normal lies
nearest to; the triangles of one direction that share edges form one chart, projected
orthographically onto the plane across that axis (a stretch of at most 1 / cos 54.7 degrees,
where a normal lies between three axes). The charts' boxes are packed in rows (tallest first)
into a square at one scale for all (the same millimetres per texel everywhere), with a gutter
of ``padding_px`` texels between charts at ``size`` px. The mesh comes back split along the
charts' borders, with ``visual.uv`` (trimesh's convention: v up, the image's bottom row at v = 0).

It serves the meshes the catalog gives no layout for (the visual hull; any model where the
catalog's own layout is not available) and is deliberately simple: no seam is hidden, and the
packing leaves about half the square empty on a cylinder.
"""
from __future__ import annotations

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

#: The two in-plane axes of each projection direction (label // 2 is the axis), chosen so that
#: a chart is seen from outside, not mirrored.
_PLANE_AXES = {0: (1, 2), 1: (2, 1), 2: (2, 0), 3: (0, 2), 4: (0, 1), 5: (1, 0)}


def _labels(mesh: trimesh.Trimesh) -> np.ndarray:
    """(f,) the axis direction of each face: 2 * axis + (1 where the normal points the negative way)."""
    fn = np.asarray(mesh.face_normals)
    axis = np.argmax(np.abs(fn), axis=1)
    neg = fn[np.arange(len(fn)), axis] < 0
    return 2 * axis + neg


def _charts(mesh: trimesh.Trimesh, labels: np.ndarray) -> np.ndarray:
    """(f,) chart index of each face: faces of one label joined across shared edges."""
    adj = np.asarray(mesh.face_adjacency)
    if len(adj):
        adj = adj[labels[adj[:, 0]] == labels[adj[:, 1]]]
    n = len(mesh.faces)
    graph = coo_matrix((np.ones(len(adj)), (adj[:, 0], adj[:, 1])) if len(adj) else ([], ([], [])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    return comp


def _project(mesh: trimesh.Trimesh, labels: np.ndarray, chart: np.ndarray):
    """(corner chart ids, corner vertex ids, (c, 2) projected corners mm) of every face corner."""
    faces = np.asarray(mesh.faces)
    V = np.asarray(mesh.vertices, float)
    corner_chart = np.repeat(chart, 3)
    corner_vert = faces.reshape(-1)
    corner_label = np.repeat(labels, 3)
    xy = np.empty((len(corner_vert), 2))
    for lab, (a, b) in _PLANE_AXES.items():
        sel = corner_label == lab
        xy[sel, 0] = V[corner_vert[sel], a]
        xy[sel, 1] = V[corner_vert[sel], b]
    return corner_chart, corner_vert, xy


def _shelf_pack(sizes: np.ndarray, width: float, pad: float) -> tuple[np.ndarray, float]:
    """Offsets (k, 2) of boxes ``sizes`` (k, 2) packed in rows of ``width``, tallest first, and
    the height used."""
    order = np.argsort(-sizes[:, 1], kind="stable")
    off = np.zeros_like(sizes)
    x = y = row_h = 0.0
    for k in order:
        w, h = sizes[k]
        if x > 0 and x + w > width:
            y += row_h + pad
            x = row_h = 0.0
        off[k] = (x, y)
        x += w + pad
        row_h = max(row_h, h)
    return off, y + row_h


def _pack(sizes: np.ndarray, pad: float) -> tuple[np.ndarray, float]:
    """Offsets of the boxes packed into a square, and its side (the smallest of a few row widths)."""
    area = float(np.sum((sizes[:, 0] + pad) * (sizes[:, 1] + pad)))
    widest = float(sizes[:, 0].max()) + pad
    best = None
    for f in (0.9, 1.0, 1.1, 1.25, 1.4, 1.6, 1.8, 2.0):
        width = max(widest, f * np.sqrt(area))
        off, height = _shelf_pack(sizes, width, pad)
        side = max(width, height)
        if best is None or side < best[1]:
            best = (off, side)
    return best


def chart_atlas(mesh: trimesh.Trimesh, size: int = 1024, padding_px: float = 4.0) -> trimesh.Trimesh:
    """``mesh`` split into box-projection charts with ``visual.uv`` in [0, 1] (module docstring);
    a gutter of ``padding_px`` texels at ``size`` px lies between charts and around the square."""
    if len(mesh.faces) == 0:
        raise ValueError("the mesh has no triangles to lay out")
    labels = _labels(mesh)
    chart = _charts(mesh, labels)
    cc, cv, xy = _project(mesh, labels, chart)
    n_charts = int(chart.max()) + 1
    lo = np.full((n_charts, 2), np.inf)
    hi = np.full((n_charts, 2), -np.inf)
    np.minimum.at(lo, cc, xy)
    np.maximum.at(hi, cc, xy)
    sizes = hi - lo
    # the gutter in mm: padding_px texels at the scale of the packing (which the gutters widen)
    _, side = _pack(sizes, 0.0)
    for _ in range(3):
        pad = padding_px * side / size
        off, side = _pack(sizes, pad)
        side += 2 * pad
    uv_corner = (xy - lo[cc] + off[cc] + pad) / side
    # one vertex per (chart, vertex) pair
    key = cc.astype(np.int64) * (len(mesh.vertices) + 1) + cv
    uniq, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    vertices = np.asarray(mesh.vertices, float)[cv[first]]
    faces = inverse.reshape(-1, 3)
    uv = uv_corner[first]
    out = trimesh.Trimesh(vertices, faces, process=False)
    out.visual = trimesh.visual.TextureVisuals(uv=uv)
    return out
