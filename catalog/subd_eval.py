"""Catmull-Clark subdivision with infinitely sharp creases and corners, and its limit surface.

The rules are those of DeRose, Kass and Truong, "Subdivision surfaces in character animation"
(SIGGRAPH 1998), as OpenSubdiv and USD apply them to edges of `creaseSharpness` 10 (infinite)
and to boundaries (boundary interpolation "edge only": a boundary edge is a crease):

- face point: the average of the face's vertices (quads, triangles and larger faces alike);
- edge point: on a crease edge the edge's midpoint, else the average of its two ends and the
  two face points beside it;
- vertex point, by the number of crease edges at the vertex: none or one (a dart) the smooth
  rule ((n - 2) V + (sum of neighbours + sum of face points) / n) / n for valence n; two the
  cubic B-spline curve rule (1/8, 6/8, 1/8) along the crease; three or more (or a vertex named
  a corner) a corner, which stays where it is.

After one step every face is a quad; limit positions then follow from the vertex's one-ring:
(n^2 V + 4 sum of edge neighbours + sum of diagonal neighbours) / (n (n + 5)) for a smooth
vertex, (1, 4, 1) / 6 along a crease, the vertex itself at a corner (a dart takes the smooth
stencil, as OpenSubdiv does). Every step and stencil is a sparse matrix, so positions at any
level, and limit positions, are linear maps of the cage's vertices (what a fit solves for).
Finite (semi-sharp) crease values are not modelled: every crease here is infinitely sharp.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Iterable, Sequence

import numpy as np
import scipy.sparse as sp

from catalog.errors import SubdError

#: OpenSubdiv's and USD's value for an infinitely sharp crease or corner
INFINITE_SHARPNESS = 10.0


@dataclass(frozen=True)
class Topology:
    """Faces as a flat vertex list and per-face sizes (outward orientation kept), crease edges
    ((m, 2) vertex pairs, all infinitely sharp) and corner vertices, over `n_vertices` points."""

    face_vertices: np.ndarray
    face_sizes: np.ndarray
    n_vertices: int
    creases: np.ndarray
    corners: np.ndarray

    @classmethod
    def from_faces(cls, faces: Sequence[Sequence[int]], n_vertices: int,
                   creases: Iterable[Sequence[int]] = (), corners: Iterable[int] = ()) -> "Topology":
        """Validated topology of `faces` (lists of 3 or more vertex indices)."""
        faces = [list(map(int, f)) for f in faces]
        if not faces:
            raise SubdError("a subdivision cage needs at least one face")
        sizes = np.array([len(f) for f in faces], dtype=np.int64)
        if sizes.min() < 3:
            raise SubdError(f"face {int(np.argmin(sizes))} has {sizes.min()} vertices; a face needs at least 3")
        flat = np.array([i for f in faces for i in f], dtype=np.int64)
        if flat.min() < 0 or flat.max() >= n_vertices:
            raise SubdError(f"face vertex indices must lie in [0, {n_vertices}); got {flat.min()} to {flat.max()}")
        if any(len(set(f)) != len(f) for f in faces):
            bad = next(i for i, f in enumerate(faces) if len(set(f)) != len(f))
            raise SubdError(f"face {bad} {faces[bad]} repeats a vertex")
        cr = np.asarray(list(creases), dtype=np.int64).reshape(-1, 2)
        co = np.asarray(sorted(set(int(c) for c in corners)), dtype=np.int64)
        if len(co) and (co.min() < 0 or co.max() >= n_vertices):
            raise SubdError(f"corner vertex indices must lie in [0, {n_vertices})")
        top = cls(flat, sizes, int(n_vertices), np.sort(cr, axis=1), co)
        top._check()
        return top

    # ------------------------------------------------------------ connectivity
    @cached_property
    def face_offsets(self) -> np.ndarray:
        return np.r_[0, np.cumsum(self.face_sizes)[:-1]]

    @cached_property
    def _half_edges(self) -> tuple[np.ndarray, ...]:
        """Per face corner: its face, the next and the previous corner of that face (indices
        into face_vertices) and its edge (from this corner to the next); and the edges' keys."""
        face = np.repeat(np.arange(len(self.face_sizes)), self.face_sizes)
        local = np.arange(len(face)) - self.face_offsets[face]
        k = self.face_sizes[face]
        nxt = self.face_offsets[face] + (local + 1) % k
        prv = self.face_offsets[face] + (local - 1) % k
        v0, v1 = self.face_vertices, self.face_vertices[nxt]
        keys = np.minimum(v0, v1) * self.n_vertices + np.maximum(v0, v1)
        edge_keys, edge = np.unique(keys, return_inverse=True)
        return face, nxt, prv, edge.ravel(), edge_keys

    @property
    def he_face(self) -> np.ndarray:
        return self._half_edges[0]

    @property
    def he_next(self) -> np.ndarray:
        return self._half_edges[1]

    @property
    def he_prev(self) -> np.ndarray:
        return self._half_edges[2]

    @property
    def he_edge(self) -> np.ndarray:
        return self._half_edges[3]

    @cached_property
    def edges(self) -> np.ndarray:
        """(E, 2) vertex pairs, smaller index first, in the order of `he_edge`."""
        keys = self._half_edges[4]
        return np.column_stack([keys // self.n_vertices, keys % self.n_vertices])

    @cached_property
    def edge_face_count(self) -> np.ndarray:
        return np.bincount(self.he_edge, minlength=len(self.edges))

    @cached_property
    def sharp_edges(self) -> np.ndarray:
        """Per edge: a crease or a boundary edge."""
        keys = self.edges[:, 0] * self.n_vertices + self.edges[:, 1]
        ck = self.creases[:, 0] * self.n_vertices + self.creases[:, 1]
        return np.isin(keys, ck) | (self.edge_face_count == 1)

    def _check(self) -> None:
        n = self.n_vertices
        v0, v1 = self.face_vertices, self.face_vertices[self.he_next]
        directed = v0 * n + v1
        if len(np.unique(directed)) != len(directed):
            _, first, counts = np.unique(directed, return_index=True, return_counts=True)
            d = directed[first[np.argmax(counts > 1)]]
            raise SubdError(f"edge ({d // n}, {d % n}) runs the same way in two faces: the cage is "
                            f"non-manifold there (more than two faces) or not consistently oriented")
        if len(self.creases):
            keys = self.edges[:, 0] * n + self.edges[:, 1]
            ck = self.creases[:, 0] * n + self.creases[:, 1]
            missing = ~np.isin(ck, keys)
            if missing.any():
                a, b = self.creases[int(np.argmax(missing))]
                raise SubdError(f"crease ({a}, {b}) is not an edge of the cage")

    @cached_property
    def vertex_kind(self) -> np.ndarray:
        """Per vertex: 0 smooth (or a dart), 2 on a crease, 3 a corner (also unused vertices)."""
        n = self.n_vertices
        valence = np.bincount(self.edges.ravel(), minlength=n)
        sharp = np.bincount(self.edges[self.sharp_edges].ravel(), minlength=n)
        kind = np.where(sharp >= 2, 2, 0)
        kind[(sharp >= 3) | (valence == 0)] = 3
        kind[self.corners] = 3
        return kind

    @property
    def all_quads(self) -> bool:
        return bool(np.all(self.face_sizes == 4))

    def faces(self) -> list[list[int]]:
        return [list(map(int, f)) for f in np.split(self.face_vertices, np.cumsum(self.face_sizes)[:-1])]

    def quads(self) -> np.ndarray:
        """(F, 4) int, for an all-quad topology."""
        if not self.all_quads:
            raise SubdError("the cage has faces other than quads; refine it once first")
        return self.face_vertices.reshape(-1, 4)


# ---------------------------------------------------------------- one step and the limit
def _face_point_matrix(top: Topology) -> sp.csr_matrix:
    """(F, n): each face point, the average of its face's vertices."""
    f = top.he_face
    return sp.csr_matrix((1.0 / top.face_sizes[f], (f, top.face_vertices)),
                         shape=(len(top.face_sizes), top.n_vertices))


def _edge_rows(top: Topology) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edge points as (rows, cols, weights) over [vertices, face points]."""
    n, E = top.n_vertices, len(top.edges)
    sharp = top.sharp_edges
    e = np.arange(E)
    w_end = np.where(sharp, 0.5, 0.25)
    he = np.flatnonzero(~sharp[top.he_edge])  # the faces beside the smooth edges
    rows = np.r_[e, e, top.he_edge[he]]
    cols = np.r_[top.edges[:, 0], top.edges[:, 1], n + top.he_face[he]]
    return rows, cols, np.r_[w_end, w_end, np.full(len(he), 0.25)]


def _vertex_rows(top: Topology) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex points as (rows, cols, weights) over [vertices, face points]."""
    n = top.n_vertices
    kind = top.vertex_kind
    valence = np.bincount(top.edges.ravel(), minlength=n).astype(float)
    v = np.arange(n)
    smooth, crease = kind == 0, kind == 2
    a, b = top.edges[:, 0], top.edges[:, 1]
    inv2 = np.where(smooth, 1.0 / np.maximum(valence, 1) ** 2, 0.0)
    self_w = np.where(smooth, (valence - 2) / np.maximum(valence, 1), np.where(crease, 0.75, 1.0))
    # smooth: the neighbours and the face points, 1/n^2 each
    he_v = top.face_vertices
    rows = [v, a, b, he_v]
    cols = [v, b, a, n + top.he_face]
    wts = [self_w, inv2[a], inv2[b], inv2[he_v]]
    # crease: 1/8 for each neighbour along a crease
    s = top.sharp_edges
    sa, sb = a[s], b[s]
    rows += [sa, sb]
    cols += [sb, sa]
    wts += [np.where(crease[sa], 0.125, 0.0), np.where(crease[sb], 0.125, 0.0)]
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)


def refine(top: Topology) -> tuple[Topology, sp.csr_matrix]:
    """One Catmull-Clark step: the child topology (all quads; vertex points first, then one
    point per edge, then one per face) and the (n_child, n) matrix from parent to child points."""
    n, E, F = top.n_vertices, len(top.edges), len(top.face_sizes)
    vr, vc, vw = _vertex_rows(top)
    er, ec, ew = _edge_rows(top)
    A = sp.csr_matrix((np.r_[vw, ew], (np.r_[vr, n + er], np.r_[vc, ec])), shape=(n + E, n + F))
    P = sp.vstack([sp.identity(n, format="csr"), _face_point_matrix(top)], format="csr")
    M = sp.vstack([A @ P, _face_point_matrix(top)], format="csr")
    M.eliminate_zeros()
    he = np.arange(len(top.face_vertices))
    quads = np.column_stack([top.face_vertices, n + top.he_edge, n + E + top.he_face,
                             n + top.he_edge[top.he_prev[he]]])
    keys = top.edges[:, 0] * n + top.edges[:, 1]
    ck = top.creases[:, 0] * n + top.creases[:, 1]
    ce = np.flatnonzero(np.isin(keys, ck))
    child_creases = np.vstack([np.column_stack([top.edges[ce, 0], n + ce]),
                               np.column_stack([n + ce, top.edges[ce, 1]])])
    child = Topology(quads.ravel(), np.full(len(quads), 4, dtype=np.int64), n + E + F,
                     np.sort(child_creases, axis=1), top.corners)
    return child, M


def limit_stencil(top: Topology) -> sp.csr_matrix:
    """(n, n): the limit position of each vertex of an all-quad topology from its one-ring."""
    q = top.quads()
    n = top.n_vertices
    kind = top.vertex_kind
    valence = np.bincount(top.edges.ravel(), minlength=n).astype(float)
    v = np.arange(n)
    smooth, crease = kind == 0, kind == 2
    den = np.where(smooth, valence * (valence + 5), 1.0)
    self_w = np.where(smooth, valence**2 / den, np.where(crease, 4.0 / 6.0, 1.0))
    a, b = top.edges[:, 0], top.edges[:, 1]
    he_v = q.ravel()
    diag = q[:, [2, 3, 0, 1]].ravel()  # the vertex across each face corner
    s = top.sharp_edges
    sa, sb = a[s], b[s]
    rows = np.r_[v, a, b, he_v, sa, sb]
    cols = np.r_[v, b, a, diag, sb, sa]
    w_edge = np.where(smooth, 4.0 / den, 0.0)
    wts = np.r_[self_w, w_edge[a], w_edge[b], np.where(smooth, 1.0 / den, 0.0)[he_v],
                np.where(crease[sa], 1.0 / 6.0, 0.0), np.where(crease[sb], 1.0 / 6.0, 0.0)]
    L = sp.csr_matrix((wts, (rows, cols)), shape=(n, n))
    L.eliminate_zeros()
    return L


# ---------------------------------------------------------------- several steps
def subdivision_matrix(top: Topology, levels: int) -> tuple[Topology, sp.csr_matrix]:
    """The topology after `levels` steps and the matrix from the cage's points to its points."""
    S = sp.identity(top.n_vertices, format="csr")
    for _ in range(levels):
        top, M = refine(top)
        S = M @ S
    return top, S.tocsr()


def limit_matrix(top: Topology, levels: int) -> tuple[Topology, sp.csr_matrix]:
    """The topology after `levels` steps (at least 1 where the cage has other faces than
    quads) and the matrix from the cage's points to the limit positions of its vertices."""
    if levels < 1 and not top.all_quads:
        raise SubdError("limit positions of a cage with triangles need at least one subdivision step")
    top, S = subdivision_matrix(top, levels)
    return top, (limit_stencil(top) @ S).tocsr()


def subdivide(points: np.ndarray, top: Topology, levels: int) -> tuple[np.ndarray, Topology]:
    """Points and topology after `levels` steps (applied step by step: no composed matrix)."""
    pts = _points(points, top)
    for _ in range(levels):
        top, M = refine(top)
        pts = M @ pts
    return pts, top


def limit_surface(points: np.ndarray, top: Topology, levels: int) -> tuple[np.ndarray, Topology]:
    """Limit positions of the vertices after `levels` steps, and that topology: points on the
    limit surface itself, joined by its quads (a dense sampling of the surface)."""
    if levels < 1 and not top.all_quads:
        raise SubdError("limit positions of a cage with triangles need at least one subdivision step")
    pts, top = subdivide(points, top, levels)
    return limit_stencil(top) @ pts, top


def _points(points: np.ndarray, top: Topology) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[0] != top.n_vertices:
        raise SubdError(f"the cage has {top.n_vertices} vertices; got points of shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise SubdError("cage points must be finite")
    return pts
