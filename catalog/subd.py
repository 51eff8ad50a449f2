"""The subdivision-surface control cage of a catalog model (the paper's second output): a quad
cage whose Catmull-Clark limit surface, creased at the model's sharp edges, follows its CAD
surface.

The cage has the topology of the model's quad mesh (rings of section samples joined by quads,
quad-fan caps; a triangle where a fan is odd), with infinitely sharp creases where the CAD
solid has an edge (`catalog.subd_structure`). Its points are solved for so that the limit
surface passes through the quad mesh's vertices (which lie on the CAD surface), and, given a
reference surface, also through the points of it nearest to a denser sampling of the limit
surface (`fit_to_reference`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from catalog.errors import SubdError
from catalog.subd_eval import INFINITE_SHARPNESS, Topology, limit_matrix, limit_surface
from catalog.subd_structure import cage_mesh

#: subdivision steps whose limit points the fit to a reference surface matches
FIT_LEVELS = 2
#: passes of the fit: limit points, their nearest points on the reference, solve again
FIT_ITERATIONS = 3
#: weight of the quad mesh's own vertices (exact surface points) against the projected ones
PIN_WEIGHT = 4.0


@dataclass
class SubdCage:
    """A Catmull-Clark control cage, mm, product frame (Z up), faces outward.

    vertices : (n, 3) float.
    faces : lists of 4 (or 3) vertex indices.
    creases : (m, 2) int vertex pairs, each edge a crease of its own; `crease_sharpness` (m,)
        holds their sharpness in USD's and OpenSubdiv's convention (10: infinitely sharp).
    corners : vertex indices where three or more creases meet (they stay put), with
        `corner_sharpness` likewise.
    """

    vertices: np.ndarray
    faces: list[list[int]]
    creases: np.ndarray
    corners: np.ndarray
    crease_sharpness: np.ndarray = field(default=None)  # type: ignore[assignment]
    corner_sharpness: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=float)
        self.faces = [list(map(int, f)) for f in self.faces]
        self.creases = np.asarray(self.creases, dtype=np.int64).reshape(-1, 2)
        self.corners = np.asarray(self.corners, dtype=np.int64).ravel()
        if self.crease_sharpness is None:
            self.crease_sharpness = np.full(len(self.creases), INFINITE_SHARPNESS)
        if self.corner_sharpness is None:
            self.corner_sharpness = np.full(len(self.corners), INFINITE_SHARPNESS)
        self.crease_sharpness = np.asarray(self.crease_sharpness, dtype=float)
        self.corner_sharpness = np.asarray(self.corner_sharpness, dtype=float)

    @property
    def topology(self) -> Topology:
        return Topology.from_faces(self.faces, len(self.vertices), self.creases, self.corners)

    def limit_surface(self, levels: int = 3) -> tuple[np.ndarray, np.ndarray]:
        """Points of the limit surface (the limit positions of the vertices after `levels`
        steps) and the (F, 4) quads that join them."""
        pts, top = limit_surface(self.vertices, self.topology, levels)
        return pts, top.quads()

    def usd_creases(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(creaseIndices, creaseLengths, creaseSharpnesses) as UsdGeomMesh takes them: each
        crease edge a crease of length 2."""
        return self.creases.ravel().copy(), np.full(len(self.creases), 2, dtype=np.int64), self.crease_sharpness.copy()

    def write_obj(self, path: Path, header: str = "") -> Path:
        """Wavefront OBJ, mm, Z up, quads kept as quads. OBJ has no creases: they are written
        as comment lines ('# crease A B SHARPNESS', 1-based like the faces; '# corner V
        SHARPNESS') that an OBJ reader skips."""
        lines = [f"# {line}" for line in header.splitlines()] if header else []
        lines += ["# Catmull-Clark control cage; creases below as comments (not part of OBJ)"]
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in self.vertices]
        lines += ["f " + " ".join(str(i + 1) for i in f) for f in self.faces]
        lines += [f"# crease {a + 1} {b + 1} {s:g}" for (a, b), s in zip(self.creases, self.crease_sharpness)]
        lines += [f"# corner {v + 1} {s:g}" for v, s in zip(self.corners, self.corner_sharpness)]
        Path(path).write_text("\n".join(lines) + "\n")
        return Path(path)


# ---------------------------------------------------------------- the fit
def interpolating_cage(targets: np.ndarray, top: Topology) -> np.ndarray:
    """Cage points whose limit surface passes through `targets` at the cage's own vertices
    (one sparse square solve per coordinate)."""
    _, L = limit_matrix(top, 1 if not top.all_quads else 0)
    L0 = L[: top.n_vertices].tocsc()
    solve = spla.factorized(L0)
    cage = np.column_stack([solve(targets[:, k]) for k in range(3)])
    residual = float(np.abs(L0 @ cage - targets).max())
    if not np.isfinite(residual) or residual > 1e-6 * max(1.0, float(np.abs(targets).max())):
        raise SubdError(f"the cage's limit interpolation is singular (residual {residual:.3g} mm)")
    return cage


def fit_to_reference(cage: np.ndarray, targets: np.ndarray, top: Topology, nearest,
                     levels: int = FIT_LEVELS, iterations: int = FIT_ITERATIONS) -> np.ndarray:
    """Refine `cage` so that its limit surface also follows a reference surface between the
    cage's vertices: least squares over the limit points after `levels` steps, each matched to
    its nearest point on the reference (`nearest(points) -> points`), the cage's own vertices
    to `targets` with weight PIN_WEIGHT; `iterations` passes (the matrix is factorised once)."""
    _, S = limit_matrix(top, levels)
    n0 = top.n_vertices
    w = np.ones(S.shape[0])
    w[:n0] = PIN_WEIGHT
    W = sp.diags(w)
    solve = spla.factorized((S.T @ W @ S).tocsc())
    for _ in range(iterations):
        goal = nearest(S @ cage)
        goal[:n0] = targets
        rhs = S.T @ (w[:, None] * goal)
        cage = np.column_stack([solve(rhs[:, k]) for k in range(3)])
    return cage


def cage_topology(model) -> tuple[np.ndarray, Topology]:
    """The cage mesh's points (on the CAD surface) and its topology with the model's creases
    and corners."""
    qm, edges = cage_mesh(model.shape, model.quad_mesh)
    verts = np.asarray(qm.vertices, dtype=float)
    creases = np.unique(np.sort(edges, axis=1), axis=0)
    top = Topology.from_faces(qm.faces, len(verts), creases)
    corners = np.flatnonzero(top.vertex_kind == 3)
    return verts, Topology.from_faces(qm.faces, len(verts), creases, corners)


def subd_cage(model, reference=None, iterations: int = FIT_ITERATIONS) -> SubdCage:
    """The subdivision control cage of a built model (`catalog.build(code, params)`).

    reference : None, or a callable mapping (k, 3) points to their nearest points on the CAD
        surface (`catalog.subd_check.CadReference(model).nearest`): the fit then also matches
        the limit surface between the quad mesh's vertices to it. Without it the limit surface
        interpolates the quad mesh's vertices (all on the CAD surface).
    """
    if not (hasattr(model, "shape") and hasattr(model, "quad_mesh")):
        raise SubdError(f"a subdivision cage is made from a built catalog model (catalog.build); got {type(model).__name__}")
    verts, top = cage_topology(model)
    cage = interpolating_cage(verts, top)
    if reference is not None and iterations > 0:
        cage = fit_to_reference(cage, verts, top, reference, iterations=iterations)
    return SubdCage(cage, top.faces(), top.creases, top.corners)
