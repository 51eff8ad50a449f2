"""How far a subdivision cage's limit surface lies from the model's CAD surface.

The reference is the CAD solid (cadquery, imported on first use) as a fine triangle mesh:
curved faces sampled on a grid of their own surface parameters, planes meshed by the kernel
(`CadReference`). Copies of the faces are meshed, so the model's own solid keeps no
triangulation from it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from catalog.subd import SubdCage

#: chord tolerance of the kernel's mesh of planar (and trimmed) faces, mm
REFERENCE_TOLERANCE_MM = 0.01
#: angular tolerance of that mesh, radians
REFERENCE_ANGLE_RAD = 0.2
#: largest spacing of the parameter grid on curved faces, mm
REFERENCE_STEP_MM = 0.5
#: subdivision steps of the limit surface's sampling when it is measured
CHECK_LEVELS = 3


def _grid_lengths(ad, u0, u1, v0, v1, k: int = 12) -> tuple[float, float]:
    """Longest length along u and along v of a face's surface, from a coarse grid."""
    us, vs = np.linspace(u0, u1, k), np.linspace(v0, v1, k)
    g = np.array([[ad.Value(u, v).Coord() for v in vs] for u in us])
    along_u = np.linalg.norm(np.diff(g, axis=0), axis=2).sum(axis=0).max()
    along_v = np.linalg.norm(np.diff(g, axis=1), axis=2).sum(axis=1).max()
    return float(along_u), float(along_v)


def _grid_face(face, step: float, max_cells: int):
    """A curved face sampled on a grid over its (u, v) bounds, step mm apart at most, as
    (points, triangles); None where the face is trimmed (the grid's area is not the face's)."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepTools import BRepTools

    ad = BRepAdaptor_Surface(face.wrapped)
    u0, u1, v0, v1 = BRepTools.UVBounds_s(face.wrapped)
    lu, lv = _grid_lengths(ad, u0, u1, v0, v1)
    nu, nv = (int(np.clip(np.ceil(x / step), 8, max_cells)) for x in (lu, lv))
    us, vs = np.linspace(u0, u1, nu + 1), np.linspace(v0, v1, nv + 1)
    pts = np.array([ad.Value(u, v).Coord() for u in us for v in vs])
    ids = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    a, b, c, d = ids[:-1, :-1].ravel(), ids[1:, :-1].ravel(), ids[1:, 1:].ravel(), ids[:-1, 1:].ravel()
    tris = np.vstack([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    t = pts[tris]
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum()
    if abs(area - face.Area()) > 1e-3 * face.Area():
        return None
    return pts, tris


def _meshed_face(face, tolerance: float, angle: float):
    """A face as the kernel meshes it (planes and trimmed faces), (points, triangles)."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.TopLoc import TopLoc_Location

    f = face.copy()
    BRepMesh_IncrementalMesh(f.wrapped, tolerance, False, angle, False)
    loc = TopLoc_Location()
    tri = BRep_Tool.Triangulation_s(f.wrapped, loc)
    trsf = loc.Transformation()
    pts = np.array([tri.Node(i).Transformed(trsf).Coord() for i in range(1, tri.NbNodes() + 1)])
    tris = np.array([[t.Value(1), t.Value(2), t.Value(3)] for t in tri.Triangles()], dtype=np.int64) - 1
    return pts, tris


class CadReference:
    """The model's CAD surface as a fine triangle mesh, with nearest-point queries.

    Curved faces are sampled on a grid of their own (u, v) parameters, `step` mm apart at most
    (the kernel's mesher does not hold a loft's faces to its deflection: it left triangles
    0.17 mm off a bottle's wall at a 0.02 mm deflection); planes, and faces trimmed inside
    their parameter bounds, are meshed by the kernel to `tolerance`.
    """

    def __init__(self, model, tolerance: float = REFERENCE_TOLERANCE_MM, angle: float = REFERENCE_ANGLE_RAD,
                 step: float = REFERENCE_STEP_MM, max_cells: int = 2000):
        from OCP.BRepAdaptor import BRepAdaptor_Surface
        from OCP.GeomAbs import GeomAbs_SurfaceType

        verts, tris, n = [], [], 0
        for face in model.solid.Faces():
            part = None
            if BRepAdaptor_Surface(face.wrapped).GetType() != GeomAbs_SurfaceType.GeomAbs_Plane:
                part = _grid_face(face, step, max_cells)
            if part is None:
                part = _meshed_face(face, tolerance, angle)
            verts.append(part[0])
            tris.append(part[1] + n)
            n += len(part[0])
        self.tolerance = tolerance
        self.vertices = np.vstack(verts)
        self.triangles = np.vstack(tris).astype(np.int64)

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
