"""Closed section curves ("reference curves" of the paper): sampled for meshes, exact for CAD.

Every section is centred on the Z axis and sampled counter-clockwise (seen from +Z) starting on
the +X axis, so rings of the same sample count line up slot by slot and join into quads.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Samples around a curved section (ellipse, superellipse, rounded rectangle).
RING_SAMPLES = 48
# Samples a superellipse's CAD spline passes through.
SPLINE_SAMPLES = 48


@dataclass(frozen=True)
class Ellipse:
    """Ellipse with half-axes `a` (X) and `b` (Y), mm. A circle when a == b."""

    a: float
    b: float

    def points(self, n: int = RING_SAMPLES) -> np.ndarray:
        """(n, 2) float, mm."""
        t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        return np.column_stack([self.a * np.cos(t), self.b * np.sin(t)])

    @property
    def half_extents(self) -> tuple[float, float]:
        return self.a, self.b

    def scaled(self, sx: float, sy: float | None = None) -> "Ellipse":
        return Ellipse(self.a * sx, self.b * (sx if sy is None else sy))

    def edges(self, z: float):
        import cadquery as cq

        V = cq.Vector
        if abs(self.a - self.b) < 1e-9:
            return [cq.Edge.makeCircle(self.a, V(0, 0, z), V(0, 0, 1))]
        if self.a >= self.b:
            return [cq.Edge.makeEllipse(self.a, self.b, V(0, 0, z), V(0, 0, 1), V(1, 0, 0))]
        # OCC wants the major radius first: the major axis along +Y, the edge started a quarter
        # turn back so that it still starts on +X and runs counter-clockwise like the others.
        return [cq.Edge.makeEllipse(self.b, self.a, V(0, 0, z), V(0, 0, 1), V(0, 1, 0), -90.0, 270.0)]

    def area(self) -> float:
        return math.pi * self.a * self.b

    def support(self, theta: np.ndarray) -> np.ndarray:
        """Support function h(theta): the section's extent along the direction at angle theta, mm."""
        return np.hypot(self.a * np.cos(theta), self.b * np.sin(theta))


@dataclass(frozen=True)
class SuperEllipse:
    """|x/a|^n + |y/b|^n = 1: n = 2 is an ellipse, larger n tends to a rectangle (top view).

    Sampled from the +X axis at equal steps of arc length plus turning (so corners get their
    share of samples); n = 2 is sampled as an ellipse. The curve's own angle parameter is
    singular on the axes for n > 2.
    """

    a: float
    b: float
    n: float = 2.0
    spline: bool = False
    """Always the sampled curve and its CAD spline, n = 2 too: a loft whose other sections are
    splines stays one compact surface when every section is one (an exact ellipse among
    splines makes the kernel raise every section's degree and merge all their knots)."""

    def _is_ellipse(self) -> bool:
        return abs(self.n - 2.0) < 1e-9 and not self.spline

    def points(self, n: int = RING_SAMPLES) -> np.ndarray:
        if self._is_ellipse():
            return Ellipse(self.a, self.b).points(n)
        t = np.linspace(0.0, 2 * np.pi, 4097)
        c, s = np.cos(t), np.sin(t)
        e = 2.0 / self.n
        dense = np.column_stack([self.a * np.sign(c) * np.abs(c) ** e, self.b * np.sign(s) * np.abs(s) ** e])
        seg = np.diff(dense, axis=0)
        length = np.hypot(seg[:, 0], seg[:, 1])
        heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        turn = np.abs(np.diff(np.r_[heading, heading[0] + 2 * np.pi]))
        # half the samples by arc length, half by turning: corners get their share
        step = length + length.sum() / (2 * np.pi) * turn
        m = np.r_[0.0, np.cumsum(step)]
        want = np.linspace(0.0, m[-1], n, endpoint=False)
        return np.column_stack([np.interp(want, m, dense[:, 0]), np.interp(want, m, dense[:, 1])])

    @property
    def half_extents(self) -> tuple[float, float]:
        return self.a, self.b

    def scaled(self, sx: float, sy: float | None = None) -> "SuperEllipse":
        return SuperEllipse(self.a * sx, self.b * (sx if sy is None else sy), self.n, self.spline)

    def support(self, theta: np.ndarray) -> np.ndarray:
        """Support function h(theta), mm: (|a cos|^q + |b sin|^q)^(1/q) with the dual exponent
        q = n / (n - 1) (the curve is convex for n >= 1)."""
        if self.n <= 1.0:
            raise ValueError(f"a superellipse of exponent {self.n} is not convex: no support function")
        q = self.n / (self.n - 1.0)
        return (np.abs(self.a * np.cos(theta)) ** q + np.abs(self.b * np.sin(theta)) ** q) ** (1.0 / q)

    def edges(self, z: float):
        if self._is_ellipse():
            return Ellipse(self.a, self.b).edges(z)
        import cadquery as cq

        # A periodic spline through the samples, with their steps as its
        # parameters: every section of a loft shares one parametrisation, so ruled surfaces join
        # the same slots that the mesh joins, and lofts do not twist.
        pts = self.points(SPLINE_SAMPLES)
        params = list(np.linspace(0.0, 1.0, SPLINE_SAMPLES + 1))
        return [cq.Edge.makeSpline([cq.Vector(float(x), float(y), z) for x, y in pts], periodic=True, parameters=params)]


@dataclass(frozen=True)
class RoundedRect:
    """Rectangle with half-sizes `a`, `b` and corner radius `r` (0 < r < min(a, b)), mm."""

    a: float
    b: float
    r: float

    def points(self, n: int = RING_SAMPLES) -> np.ndarray:
        if n % 4:
            raise ValueError("rounded-rectangle rings need a multiple of 4 samples")
        k = n // 4 - 1  # arc samples per corner, ends included
        a, b, r = self.a, self.b, self.r
        th = np.linspace(0.0, np.pi / 2, k)
        arc = np.column_stack([a - r + r * np.cos(th), b - r + r * np.sin(th)])
        q0 = np.vstack([[a, 0.0], arc])                       # from +X mid-edge to the top edge
        q1 = np.vstack([[0.0, b], (arc * [-1, 1])[::-1]])     # mirrored about Y
        return np.vstack([q0, q1, -q0, -q1])

    @property
    def half_extents(self) -> tuple[float, float]:
        return self.a, self.b

    def edges(self, z: float):
        import cadquery as cq

        a, b, r = self.a, self.b, self.r
        V = lambda x, y: cq.Vector(float(x), float(y), z)  # noqa: E731
        m = r * (1 - math.sqrt(0.5))  # arc midpoint inset from the corner
        corners = [  # (arc start, arc middle, arc end), counter-clockwise from the +X edge
            ((a, b - r), (a - m, b - m), (a - r, b)),
            ((-(a - r), b), (-(a - m), b - m), (-a, b - r)),
            ((-a, -(b - r)), (-(a - m), -(b - m)), (-(a - r), -b)),
            ((a - r, -b), (a - m, -(b - m)), (a, -(b - r))),
        ]
        edges = [cq.Edge.makeLine(V(a, 0), V(*corners[0][0]))]
        for i, (s, mid, e) in enumerate(corners):
            edges.append(cq.Edge.makeThreePointArc(V(*s), V(*mid), V(*e)))
            nxt = corners[(i + 1) % 4][0] if i < 3 else (a, 0)
            edges.append(cq.Edge.makeLine(V(*e), V(*nxt)))
        return edges

    def area(self) -> float:
        return 4 * self.a * self.b - (4 - math.pi) * self.r**2

    def support(self, theta: np.ndarray) -> np.ndarray:
        """Support function h(theta), mm: the inner rectangle's plus the corner radius."""
        return (self.a - self.r) * np.abs(np.cos(theta)) + (self.b - self.r) * np.abs(np.sin(theta)) + self.r


@dataclass(frozen=True)
class Rect:
    """Sharp rectangle with half-sizes `a`, `b`; sampled at its 4 corners."""

    a: float
    b: float

    def points(self, n: int = 4) -> np.ndarray:
        a, b = self.a, self.b
        return np.array([[a, -b], [a, b], [-a, b], [-a, -b]], dtype=float)

    @property
    def half_extents(self) -> tuple[float, float]:
        return self.a, self.b

    def edges(self, z: float):
        import cadquery as cq

        pts = [cq.Vector(float(x), float(y), z) for x, y in self.points()]
        return cq.Wire.makePolygon(pts, close=True).Edges()

    def support(self, theta: np.ndarray) -> np.ndarray:
        """Support function h(theta), mm."""
        return self.a * np.abs(np.cos(theta)) + self.b * np.abs(np.sin(theta))


@dataclass(frozen=True)
class BulgedRect:
    """Rectangle with corners at (±a, ±b) whose sides bow outward as circular arcs: the ±X
    sides by `ex` at their middle, the ±Y sides by `ey` (mm; 0 is a straight side). Sampled
    at its corners and evenly along each side, counter-clockwise from the +X side's middle."""

    a: float
    b: float
    ex: float = 0.0
    ey: float = 0.0

    @property
    def half_extents(self) -> tuple[float, float]:
        return self.a + self.ex, self.b + self.ey

    def _side(self, p0, p1, sag, k):
        """k points from p0 towards p1 (p1 excluded) on the arc of sagitta `sag` (outward)."""
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        t = np.linspace(0.0, 1.0, k, endpoint=False)
        chord = p1 - p0
        out = np.array([chord[1], -chord[0]]) / np.linalg.norm(chord)  # right of p0->p1: outward for CCW
        if sag < 1e-6:
            return p0 + t[:, None] * chord
        L = np.linalg.norm(chord) / 2
        R = (L**2 + sag**2) / (2 * sag)
        mid = (p0 + p1) / 2
        centre = mid - out * (R - sag)
        th0 = np.arcsin(L / R)
        th = -th0 + 2 * th0 * t  # from p0's angle to p1's, about `out`
        along = chord / np.linalg.norm(chord)
        return centre + R * (np.cos(th)[:, None] * out + np.sin(th)[:, None] * along)

    def points(self, n: int = RING_SAMPLES) -> np.ndarray:
        if n % 8:
            raise ValueError("bulged-rectangle rings need a multiple of 8 samples")
        a, b, k = self.a, self.b, n // 4
        h = k // 2
        right = self._side((a, -b), (a, b), self.ex, k)
        top = self._side((a, b), (-a, b), self.ey, k)
        left = self._side((-a, b), (-a, -b), self.ex, k)
        bottom = self._side((-a, -b), (a, -b), self.ey, k)
        ring = np.vstack([right, top, left, bottom])
        return np.roll(ring, -h, axis=0)  # start on +X, like every other section

    def edges(self, z: float):
        import cadquery as cq

        a, b = self.a, self.b
        V = lambda q: cq.Vector(float(q[0]), float(q[1]), z)  # noqa: E731
        corners = [(a, -b), (a, b), (-a, b), (-a, -b)]
        mids = [(a + self.ex, 0.0), (0.0, b + self.ey), (-a - self.ex, 0.0), (0.0, -b - self.ey)]
        sags = [self.ex, self.ey, self.ex, self.ey]
        pieces = []
        for i in range(4):
            p0, p1 = corners[i], corners[(i + 1) % 4]
            if sags[i] < 1e-6:
                pieces.append([cq.Edge.makeLine(V(p0), V(mids[i])), cq.Edge.makeLine(V(mids[i]), V(p1))])
            else:
                # each side in two arcs, split at its middle, so every section of a loft has
                # the same eight edges starting on +X whatever its bulge
                q0 = self._side(p0, p1, sags[i], 4)[1]
                q1 = self._side(p0, p1, sags[i], 4)[3]
                pieces.append([cq.Edge.makeThreePointArc(V(p0), V(q0), V(mids[i])),
                               cq.Edge.makeThreePointArc(V(mids[i]), V(q1), V(p1))])
        flat = [e for side in pieces for e in side]
        return flat[1:] + flat[:1]  # start at the +X side's middle


SUPPORT_SAMPLES = 1440  # directions over the full turn at which `convex_distance` compares sections


def convex_distance(s1, s2, samples: int = SUPPORT_SAMPLES) -> float:
    """Hausdorff distance (mm) between two convex sections in place (both centred on the Z
    axis, as the catalog builds them): the largest difference of their support functions over
    all directions, exact up to the direction sampling (Schneider, "Convex Bodies", 1.8)."""
    theta = np.linspace(0.0, 2 * np.pi, samples, endpoint=False)
    return float(np.max(np.abs(s1.support(theta) - s2.support(theta))))
