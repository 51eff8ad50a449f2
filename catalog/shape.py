"""Shapes as the paper models them: closed sections stacked along Z, joined by ruled or smooth
lofts, with planar bottom and top; or a profile revolved about Z; or a profile extruded along Y.

Each shape gives both its CAD solid (cadquery, imported lazily) and its quad-dominant mesh
built from the same structure: rings of section samples joined by quads, quad-fan caps.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Sequence, Union

import numpy as np

from catalog.errors import BuildError
from catalog.mesh import QuadMesh
from catalog.sections import RING_SAMPLES, Ellipse, Rect, RoundedRect, SuperEllipse

Section = Union[Ellipse, SuperEllipse, RoundedRect, Rect]

# Vertices closer than this are the same vertex (mm).
MERGE_TOL = 1e-6


@dataclass
class Run:
    """Sections joined by one kind of surface: `ruled` (straight lines between consecutive
    sections: extrusions, tapers) or `smooth` (one loft through all of them)."""

    kind: Literal["ruled", "smooth"]
    stations: list[tuple[float, Section]]

    def __post_init__(self) -> None:
        if len(self.stations) < 2:
            raise BuildError("a run needs at least two sections")
        zs = [z for z, _ in self.stations]
        if any(z1 < z0 for z0, z1 in zip(zs, zs[1:])):
            raise BuildError(f"sections of a run must rise along Z, got z = {zs}")


# Detail levels of the mesh (level 0 is the full mesh; lower levels are LODs that share its UV
# layout and texture): samples per curved ring, and the stride through the inner sections of
# a smooth run or the inner points of a smooth profile piece (corners, ruled sections and
# the ends of every run stay at every level).
DETAIL_RING_SAMPLES = (RING_SAMPLES, 24, 16)
DETAIL_STRIDE = (1, 2, 4)


def _ring_count(sec: Section, samples: int = RING_SAMPLES) -> int:
    return 4 if isinstance(sec, Rect) else samples


def detail_level(detail: int) -> tuple[int, int]:
    """(samples per curved ring, stride through inner sections) of a detail level."""
    if isinstance(detail, bool) or not isinstance(detail, (int, np.integer)) or not 0 <= detail < len(DETAIL_STRIDE):
        raise BuildError(f"mesh detail level must be an integer 0..{len(DETAIL_STRIDE) - 1} (0 the full mesh), got {detail!r}")
    return DETAIL_RING_SAMPLES[detail], DETAIL_STRIDE[detail]


def _kept(inner: Sequence[int | None], stride: int, keep: Sequence[int] = ()) -> list[int]:
    """Indices kept at a stride: those that are no inner point (None), inner points whose
    position in their piece is a multiple of `stride`, and every index in `keep`."""
    forced = set(int(k) for k in keep)
    return [i for i, k in enumerate(inner) if k is None or k % stride == 0 or i in forced]


def _widest_inner(positions: Sequence[int], sizes) -> int | None:
    """Of a piece's inner points (their indices), the one of the largest size (`sizes[i]`;
    kept at every level, so that a coarser mesh keeps the overall size)."""
    if not positions:
        return None
    return positions[int(np.argmax([sizes[i] for i in positions]))]


def _section_ring(z: float, sec: Section, samples: int = RING_SAMPLES) -> np.ndarray:
    pts = sec.points(_ring_count(sec, samples))
    return np.column_stack([pts, np.full(len(pts), z)])


def _cap_faces(center: int, ring: np.ndarray, up: bool) -> list[list[int]]:
    """Quad fan over a closed ring of vertex indices (a single quad for a 4-ring)."""
    n = len(ring)
    if n == 4:
        f = [ring[0], ring[1], ring[2], ring[3]]
        return [f if up else f[::-1]]
    faces = []
    for i in range(0, n, 2):
        a, b, c = ring[i], ring[(i + 1) % n], ring[(i + 2) % n]
        faces.append([center, a, b, c] if up else [center, c, b, a])
    if n % 2:  # odd ring: close with one triangle
        faces[-1] = [center, ring[n - 1], ring[0]] if up else [center, ring[0], ring[n - 1]]
    return faces


def rings_to_mesh(rings: Sequence[np.ndarray]) -> QuadMesh:
    """Join rings ((n, 3) each, counter-clockwise seen from +Z, bottom to top) into a closed mesh.

    Consecutive rings are joined by quads; rings at the same Z make a planar annulus (a step).
    Bottom and top are quad fans.
    """
    n = len(rings[0])
    if any(len(r) != n for r in rings):
        raise BuildError("all rings of a shape need the same number of samples")
    verts = [np.asarray(r, dtype=float) for r in rings]
    ring_idx = [np.arange(n) + j * n for j in range(len(rings))]
    faces: list[list[int]] = []
    for lo, hi in zip(ring_idx, ring_idx[1:]):
        for i in range(n):
            i1 = (i + 1) % n
            faces.append([lo[i], lo[i1], hi[i1], hi[i]])
    bottom_c = len(rings) * n
    top_c = bottom_c + 1
    centers = [np.r_[0.0, 0.0, rings[0][0, 2]], np.r_[0.0, 0.0, rings[-1][0, 2]]]
    if n == 4:
        centers = []  # single-quad caps need no centre vertex
    faces += _cap_faces(bottom_c, ring_idx[0], up=False)
    faces += _cap_faces(top_c, ring_idx[-1], up=True)
    v = np.vstack(verts + ([np.array(centers)] if centers else []))
    return QuadMesh(v, faces)


@dataclass
class Stack:
    """Runs of sections stacked bottom to top. A run starts where the previous one ends: with the
    same section (a continuous wall) or another one at the same Z (a step: cap over neck)."""

    runs: list[Run]

    def _ring_stations(self) -> tuple[list[tuple[float, Section]], list[np.ndarray], list[int | None]]:
        """The sections that make rings, bottom to top (a section equal to the one before it
        makes none), their full-detail rings, and for each its position inside its smooth
        run (None at a run's ends and in ruled runs, the rings every detail level keeps)."""
        stations: list[tuple[float, Section]] = []
        out: list[np.ndarray] = []
        inner: list[int | None] = []
        for run in self.runs:
            start = len(out)
            for k, (z, sec) in enumerate(run.stations):
                ring = _section_ring(z, sec)
                if out and np.allclose(out[-1], ring, atol=MERGE_TOL):
                    continue
                stations.append((z, sec))
                out.append(ring)
                inner.append(k if run.kind == "smooth" and 0 < k < len(run.stations) - 1 else None)
            ids = [i for i in range(start, len(out)) if inner[i] is not None]
            if ids:
                inner[_widest_inner(ids, {i: float(np.ptp(out[i][:, 0]) + np.ptp(out[i][:, 1])) for i in ids})] = None
        return stations, out, inner

    def rings(self) -> list[np.ndarray]:
        return self._ring_stations()[1]

    def ring_ids(self, detail: int = 0, keep: Sequence[int] = ()) -> list[int]:
        """Which of the full-detail rings (their indices in `rings()`) a detail level keeps;
        `keep`: indices kept at every level."""
        _, stride = detail_level(detail)
        return _kept(self._ring_stations()[2], stride, keep)

    def rings_at(self, detail: int = 0, keep: Sequence[int] = ()) -> tuple[list[np.ndarray], list[int]]:
        """The rings of a detail level and their indices among the full-detail rings."""
        samples, stride = detail_level(detail)
        stations, full, inner = self._ring_stations()
        ids = _kept(inner, stride, keep)
        if detail == 0:
            return [full[i] for i in ids], ids
        return [_section_ring(*stations[i], samples) for i in ids], ids

    def quad_mesh(self, detail: int = 0, keep: Sequence[int] = ()) -> QuadMesh:
        """The quad mesh; `detail` > 0 a coarser one (`DETAIL_RING_SAMPLES`, `DETAIL_STRIDE`)
        that keeps the full-detail rings listed in `keep`."""
        return rings_to_mesh(self.rings_at(detail, keep)[0])

    def solid(self):
        import cadquery as cq

        solids = []
        for run in self._cad_runs():
            wires = [cq.Wire.assembleEdges(sec.edges(z)) for z, sec in run.stations]
            solids.append(loft(wires, ruled=run.kind == "ruled"))
        return fuse_solids(solids)

    def _cad_runs(self) -> list[Run]:
        """Runs as lofted: neighbouring ruled runs that share their boundary section are one
        ruled loft (one solid, no boolean to join them)."""
        out: list[Run] = []
        for run in self.runs:
            prev = out[-1] if out else None
            if prev is not None and prev.kind == run.kind == "ruled" and prev.stations[-1] == run.stations[0]:
                out[-1] = Run("ruled", prev.stations + run.stations[1:])
            else:
                out.append(run)
        return out


# Highest degree of a smooth loft across its sections. OCC's default (8) makes the surface
# oscillate between unevenly spaced sections; cubic follows them.
LOFT_MAX_DEGREE = 3


def loft(wires, ruled: bool):
    """A solid through closed `wires` (bottom to top), with planar end caps."""
    import cadquery as cq
    from OCP.Approx import Approx_ParametrizationType
    from OCP.BRepOffsetAPI import BRepOffsetAPI_ThruSections

    builder = BRepOffsetAPI_ThruSections(True, ruled, 1e-6)
    if not ruled:
        builder.SetMaxDegree(LOFT_MAX_DEGREE)
        builder.SetParType(Approx_ParametrizationType.Approx_ChordLength)
    builder.CheckCompatibility(False)
    for w in wires:
        builder.AddWire(w.wrapped)
    try:
        builder.Build()
        shape = builder.Shape()
    except Exception as exc:  # OCC raises StdFail_NotDone and friends
        raise BuildError(f"loft through {len(wires)} sections failed: {exc}") from exc
    return cq.Solid(shape)


def fuse_solids(solids):
    """Glue solids that touch along shared faces into one solid."""
    import cadquery as cq

    shape = solids[0]
    for s in solids[1:]:
        shape = shape.fuse(s, glue=True)
    if len(solids) > 1:
        shape = shape.clean()
    found = shape.Solids()
    if len(found) != 1:
        raise BuildError(f"expected one solid, the CAD kernel made {len(found)}")
    return cq.Solid(found[0].wrapped)


def _split_smooth(profile: np.ndarray, corner_deg: float = 35.0) -> list[np.ndarray]:
    """Split a (r, z) polyline at corners (turns sharper than `corner_deg`) into segments."""
    d = np.diff(profile, axis=0)
    ang = np.arctan2(d[:, 1], d[:, 0])
    turn = np.abs(np.angle(np.exp(1j * np.diff(ang))))
    cuts = [0] + [i + 1 for i, t in enumerate(turn) if np.degrees(t) > corner_deg] + [len(profile) - 1]
    return [profile[a : b + 1] for a, b in zip(cuts, cuts[1:]) if b > a]


def _simple_section(profile: np.ndarray) -> bool:
    """Whether a (radius, z) profile closed along the axis is a simple polygon."""
    from shapely.geometry import Polygon

    p = np.asarray(profile, dtype=float)
    ring = np.vstack([[0.0, p[0, 1]], p, [0.0, p[-1, 1]]])
    poly = Polygon(ring)
    return bool(poly.is_valid and poly.area > 0 and p[-1, 1] > p[0, 1])


@dataclass
class Revolved:
    """A profile of (radius, z) points, bottom to top, revolved about the Z axis.

    smooth : for each of the m - 1 profile segments, whether it lies on a smooth curve (drawn
        as a spline through the points in CAD) or is straight; None finds straight runs and
        corners from the points themselves (turns over 35 degrees are corners).
    """

    profile: np.ndarray  # (m, 2) float, mm
    smooth: list[bool] | None = None

    def __post_init__(self) -> None:
        p = np.asarray(self.profile, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2 or len(p) < 2:
            raise BuildError(f"a revolve profile is an (m, 2) array of (radius, z) points, got shape {p.shape}")
        if not np.all(np.isfinite(p)):
            raise BuildError("revolve profile has non-finite points")
        if np.any(p[:, 0] <= 0):
            raise BuildError("revolve profile radii must be positive (the axis is added by the revolve)")
        if np.any(np.diff(p[:, 1]) < -1e-9) and not _simple_section(p):
            # z may fall back only where the section stays one simple polygon (a recessed lid
            # inside a rim, say): the profile must not cross itself or the axis
            raise BuildError("revolve profile z must not decrease from bottom to top, unless the profile "
                             "(closed along the axis) is a simple polygon, e.g. a lid recessed inside a rim")
        keep = np.r_[True, np.any(np.abs(np.diff(p, axis=0)) > MERGE_TOL, axis=1)]
        if self.smooth is not None:
            if len(self.smooth) != len(p) - 1:
                raise BuildError("revolve 'smooth' needs one flag per profile segment")
            flags = np.asarray(self.smooth, dtype=bool)
            # a dropped duplicate point merges its two segments; keep the later flag
            self.smooth = [bool(f) for f, k in zip(flags, keep[1:]) if k]
        self.profile = p[keep]

    def rings(self) -> list[np.ndarray]:
        out = []
        for r, z in self.profile:
            pts = Ellipse(r, r).points(RING_SAMPLES)
            out.append(np.column_stack([pts, np.full(len(pts), z)]))
        return out

    def _inner_points(self) -> list[int | None]:
        """For each profile point, its position inside a smooth piece of the profile (None at
        corners, ends of pieces and on straight pieces: the points every detail level keeps)."""
        inner: list[int | None] = [None] * len(self.profile)
        start = 0
        for seg in self._segments():
            if len(seg) > 2:
                ids = list(range(start + 1, start + len(seg) - 1))
                for i in ids:
                    inner[i] = i - start
                widest = _widest_inner(ids, list(self.profile[:, 0]))
                inner[widest] = None
            start += len(seg) - 1
        return inner

    def ring_ids(self, detail: int = 0, keep: Sequence[int] = ()) -> list[int]:
        """Which profile points (rings) a detail level keeps; `keep`: kept at every level."""
        _, stride = detail_level(detail)
        return _kept(self._inner_points(), stride, keep)

    def rings_at(self, detail: int = 0, keep: Sequence[int] = ()) -> tuple[list[np.ndarray], list[int]]:
        """The rings of a detail level and their indices among the full-detail rings."""
        samples, _ = detail_level(detail)
        ids = self.ring_ids(detail, keep)
        if detail == 0:
            full = self.rings()
            return [full[i] for i in ids], ids
        return [_section_ring(z, Ellipse(r, r), samples) for r, z in self.profile[ids]], ids

    def quad_mesh(self, detail: int = 0, keep: Sequence[int] = ()) -> QuadMesh:
        """The quad mesh; `detail` > 0 a coarser one that keeps the rings listed in `keep`."""
        return rings_to_mesh(self.rings_at(detail, keep)[0])

    def _segments(self) -> list[np.ndarray]:
        """Pieces of the profile: splines through smooth runs of segments, straight lines else."""
        p = self.profile
        if self.smooth is None:
            return _split_smooth(p)
        segs, i = [], 0
        while i < len(p) - 1:
            if self.smooth[i]:
                j = i
                while j < len(p) - 1 and self.smooth[j]:
                    j += 1
                segs.append(p[i : j + 1])
                i = j
            else:
                segs.append(p[i : i + 2])
                i += 1
        return segs

    def solid(self):
        import cadquery as cq

        V = lambda r, z: cq.Vector(float(r), 0.0, float(z))  # noqa: E731
        p = self.profile
        edges = [cq.Edge.makeLine(V(0, p[0, 1]), V(*p[0]))]
        for seg in self._segments():
            if len(seg) == 2:
                edges.append(cq.Edge.makeLine(V(*seg[0]), V(*seg[1])))
            else:
                edges.append(cq.Edge.makeSpline([V(*q) for q in seg]))
        edges.append(cq.Edge.makeLine(V(*p[-1]), V(0, p[-1, 1])))
        edges.append(cq.Edge.makeLine(V(0, p[-1, 1]), V(0, p[0, 1])))
        face = cq.Face.makeFromWires(cq.Wire.assembleEdges(edges))
        return cq.Solid.revolve(face, 360.0, cq.Vector(0, 0, 0), cq.Vector(0, 0, 1))


@dataclass
class ExtrudedProfile:
    """A convex profile in the XZ plane, (m, 2) points counter-clockwise seen from -Y, extruded
    symmetrically along Y by `depth` (a box with an arched lid)."""

    profile: np.ndarray
    depth: float
    arcs: list[tuple[int, int, int]] = field(default_factory=list)  # (start, mid, end) indices drawn as arcs in CAD

    def point_ids(self, detail: int = 0, keep: Sequence[int] = ()) -> list[int]:
        """Which profile points a detail level keeps: every corner, each arc's ends and crest,
        its inner points at the level's stride; `keep`: kept at every level."""
        _, stride = detail_level(detail)
        inner: list[int | None] = [None] * len(self.profile)
        for start, mid, end in self.arcs:
            for i in range(start + 1, end):
                if i != mid and i < len(inner):
                    inner[i] = i - start
        return _kept(inner, stride, keep)

    def quad_mesh(self, detail: int = 0, keep: Sequence[int] = ()) -> QuadMesh:
        """The quad mesh; `detail` > 0 a coarser one (fewer points on the arcs)."""
        p = np.asarray(self.profile, dtype=float)
        if detail:
            p = p[self.point_ids(detail, keep)]
        m = len(p)
        h = self.depth / 2
        front = np.column_stack([p[:, 0], np.full(m, -h), p[:, 1]])
        back = np.column_stack([p[:, 0], np.full(m, h), p[:, 1]])
        c = p.mean(axis=0)
        verts = np.vstack([front, back, [[c[0], -h, c[1]], [c[0], h, c[1]]]])
        faces: list[list[int]] = []
        for i in range(m):
            i1 = (i + 1) % m
            # profile CCW seen from -Y: outward side normal for (f_i, b_i, b_i1, f_i1)
            faces.append([i, m + i, m + i1, i1])
        front_ring = np.arange(m)
        back_ring = np.arange(m) + m
        # front cap faces -Y: its ring is CCW seen from -Y, so it is a "top" cap in that direction
        faces += _cap_faces(2 * m, front_ring, up=True)
        faces += _cap_faces(2 * m + 1, back_ring, up=False)
        return QuadMesh(verts, faces)

    def solid(self):
        import cadquery as cq

        p = np.asarray(self.profile, dtype=float)
        h = self.depth / 2
        V = lambda q: cq.Vector(float(q[0]), -h, float(q[1]))  # noqa: E731
        arc_at = {s: (mid, e) for s, mid, e in self.arcs}
        edges = []
        i, m = 0, len(p)
        while i < m:
            if i in arc_at:
                mid, e = arc_at[i]
                edges.append(cq.Edge.makeThreePointArc(V(p[i]), V(p[mid]), V(p[e % m])))
                i = e
            else:
                edges.append(cq.Edge.makeLine(V(p[i]), V(p[(i + 1) % m])))
                i += 1
        face = cq.Face.makeFromWires(cq.Wire.assembleEdges(edges))
        return cq.Solid.extrudeLinear(face, cq.Vector(0, self.depth, 0))


def solid_volume(solid) -> float:
    """Volume of a CAD solid, mm^3, by adaptive integration. (The kernel's fixed-order default
    under-samples B-spline faces with many knot spans: it was 2% off on superellipse walls.)"""
    from OCP.BRepGProp import BRepGProp
    from OCP.GProp import GProp_GProps

    props = GProp_GProps()
    BRepGProp.VolumeProperties_s(solid.wrapped, props, 1e-7, True)
    return float(props.Mass())

