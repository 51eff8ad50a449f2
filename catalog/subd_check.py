"""How far a subdivision cage's limit surface lies from the model's CAD surface.

The reference is the CAD solid (cadquery, imported on first use) tessellated by the kernel to
an absolute chord tolerance (`REFERENCE_TOLERANCE_MM`); the distances below are therefore
exact to within that tolerance. A copy of the solid is meshed, so the model's own solid keeps
no triangulation from it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from catalog.subd import SubdCage

#: chord tolerance of the CAD tessellation the limit surface is measured against, mm
REFERENCE_TOLERANCE_MM = 0.01
#: angular tolerance of that tessellation, radians
REFERENCE_ANGLE_RAD = 0.2
#: subdivision steps of the limit surface's sampling when it is measured
CHECK_LEVELS = 3


class CadReference:
    """The model's CAD surface as a fine triangle mesh, with nearest-point queries."""

    def __init__(self, model, tolerance: float = REFERENCE_TOLERANCE_MM, angle: float = REFERENCE_ANGLE_RAD):
        from OCP.BRepMesh import BRepMesh_IncrementalMesh

        solid = model.solid.copy()
        BRepMesh_IncrementalMesh(solid.wrapped, tolerance, False, angle, True)
        verts, tris = solid.tessellate(tolerance, angle)  # reuses the triangulation just made
        self.tolerance = tolerance
        self.vertices = np.array([(v.x, v.y, v.z) for v in verts], dtype=float)
        self.triangles = np.asarray(tris, dtype=np.int64).reshape(-1, 3)

    def nearest(self, points: np.ndarray) -> np.ndarray:
        """(k, 3): the point of the CAD surface nearest to each of `points`."""
        import igl

        _, _, closest = igl.point_mesh_squared_distance(np.ascontiguousarray(points, dtype=float),
                                                        self.vertices, self.triangles)
        return closest

    def distance(self, points: np.ndarray) -> np.ndarray:
        import igl

        d2, _, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(points, dtype=float),
                                                   self.vertices, self.triangles)
        return np.sqrt(d2)

    def samples(self, count: int, seed: int = 0) -> np.ndarray:
        """`count` points spread uniformly by area over the CAD surface, and its mesh nodes."""
        tri = self.vertices[self.triangles]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        rng = np.random.default_rng(seed)
        pick = rng.choice(len(tri), size=count, p=area / area.sum())
        u, v = rng.random(count), rng.random(count)
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        t = tri[pick]
        pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
        return np.vstack([pts, self.vertices])


@dataclass(frozen=True)
class Deviation:
    """Distances between a cage's limit surface and the CAD surface, mm.

    max_mm, p95_mm, mean_mm : of the limit surface's points (the limit positions of the
        vertices after `levels` steps) to the CAD surface.
    back_max_mm : of points spread over the CAD surface to the limit surface: whether the limit
        surface covers all of it.
    """

    max_mm: float
    p95_mm: float
    mean_mm: float
    back_max_mm: float
    points: int
    levels: int


def _to_mesh_distance(points: np.ndarray, verts: np.ndarray, quads: np.ndarray) -> np.ndarray:
    import igl

    tris = np.vstack([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    d2, _, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(points, dtype=float), verts, tris)
    return np.sqrt(d2)


def cage_deviation(cage: SubdCage, reference: CadReference, levels: int = CHECK_LEVELS,
                   back_samples: int = 20000) -> Deviation:
    """How far the limit surface of `cage` lies from `reference`, both ways."""
    pts, quads = cage.limit_surface(levels)
    d = reference.distance(pts)
    back = _to_mesh_distance(reference.samples(back_samples), pts, quads)
    return Deviation(float(d.max()), float(np.percentile(d, 95)), float(d.mean()), float(back.max()),
                     len(pts), levels)
