"""The subdivision cage's mesh and creases, read from a shape's structure.

The cage mesh is the model's quad mesh (rings of section samples joined by quads, quad-fan
caps), with extra columns where a rounded rectangle's straight side meets its dense corner
arc, and extra rings where the points of a revolved spline profile are spaced unevenly (a
uniform subdivision surface through unevenly spaced samples ripples between them). Its creases lie where the CAD solid has an edge, which the shape's structure says:

- Stack: the rim of both caps, every ring where two runs meet (a step such as a cap over a
  neck, a taper meeting a smooth body, two smooth lofts end to end), every station inside a
  ruled run, and the lines through the corners of Rect and BulgedRect sections;
- Revolved: both cap rims and every profile point where two pieces of the CAD profile (a spline
  through a smooth run, a straight line) meet;
- ExtrudedProfile: both cap rims and the straight edges along Y at the profile's corners.

A dihedral angle alone would not do: the tip of a flat ellipse (a pouch's seal, a crimp) turns
by more than a box's edge between two samples, yet is smooth.
"""
from __future__ import annotations

import numpy as np

from catalog.errors import SubdError
from catalog.mesh import QuadMesh
from catalog.sections import BulgedRect, Rect, RoundedRect
from catalog.shape import ExtrudedProfile, Revolved, Stack, rings_to_mesh

#: largest ratio of neighbouring ring spacings where a section's straight side meets its dense
#: rounded corner: the cage puts extra columns there (a uniform spline rings otherwise)
GRADE_RATIO = 2.0


def ring_edges(start: int, n: int) -> np.ndarray:
    """(n, 2): the edges of the closed ring of vertices start .. start + n - 1."""
    i = np.arange(n)
    return np.column_stack([start + i, start + (i + 1) % n])


def _section_corners(sec, n: int) -> set[int]:
    """Ring samples at the corners of a section (every sample of a Rect; the four corners
    where a BulgedRect's arcs meet)."""
    if isinstance(sec, Rect):
        return set(range(4))
    if isinstance(sec, BulgedRect):
        pts = sec.points(n)
        return set(np.flatnonzero(np.all(np.isclose(np.abs(pts), [sec.a, sec.b], atol=1e-9), axis=1)).tolist())
    return set()


def _stack_rings(stack: Stack, rings: list[np.ndarray]) -> tuple[list[int], list[set[int]]]:
    """For the rings as `Stack.rings` makes them: those on a CAD edge (all but the stations
    inside one smooth run) and, per ring, its section's corner samples."""
    n = len(rings[0])
    smooth: list[bool] = []
    corners: list[set[int]] = []
    last = None
    for run in stack.runs:
        for j, (z, sec) in enumerate(run.stations):
            pts = sec.points(n)  # a Rect gives its 4 corners whatever n
            ring = np.column_stack([pts, np.full(len(pts), z)])
            inner = run.kind == "smooth" and 0 < j < len(run.stations) - 1
            if last is not None and np.allclose(last, ring, atol=1e-6):
                smooth[-1] = smooth[-1] and inner
                continue
            smooth.append(inner)
            corners.append(_section_corners(sec, n))
            last = ring
    if len(smooth) != len(rings):
        raise SubdError(f"the stack's {len(rings)} rings do not match its {len(smooth)} distinct stations")
    smooth[0] = smooth[-1] = False
    return [j for j, s in enumerate(smooth) if not s], corners


def graded_counts(gaps: np.ndarray, ratio: float = GRADE_RATIO) -> np.ndarray:
    """Into how many equal parts to cut each of a chain of gaps so that neighbouring parts
    differ by at most `ratio` (the smallest gap is never cut)."""
    gaps = np.asarray(gaps, dtype=float)
    k = np.ones(len(gaps), dtype=np.int64)
    while True:
        part = gaps / k
        grow = np.zeros(len(gaps), dtype=bool)
        grow[1:] |= part[1:] > ratio * part[:-1]
        grow[:-1] |= part[:-1] > ratio * part[1:]
        if not grow.any():
            return k
        k[grow] += 1


def _graded_profile(shape: Revolved) -> tuple[np.ndarray, list[int]]:
    """The revolve's profile with points added along each spline piece where the spacing of
    its points jumps (on the CAD's own curve: the chord-length, not-a-knot cubic through the
    piece's points, as the kernel interpolates them), and the indices where pieces meet."""
    from scipy.interpolate import CubicSpline

    out, joints = [shape.profile[:1]], [0]
    for seg in shape._segments():  # the pieces the CAD solid is revolved from
        gap = np.linalg.norm(np.diff(seg, axis=0), axis=1)
        k = graded_counts(gap) if len(seg) > 2 else np.ones(1, dtype=np.int64)
        if k.max() == 1:
            out.append(seg[1:])
        else:
            chord = np.r_[0.0, np.cumsum(gap)]
            t = np.concatenate([np.linspace(c0, c1, n + 1)[1:] for c0, c1, n in zip(chord, chord[1:], k)])
            pts = CubicSpline(chord, seg, bc_type="not-a-knot")(t)
            pts[np.cumsum(k) - 1] = seg[1:]  # the profile's own points exactly
            out.append(pts)
        joints.append(joints[-1] + int(k.sum()))
    return np.vstack(out), joints


def _extruded_creases(shape: ExtrudedProfile) -> np.ndarray:
    """Both cap rims, and the straight edges along Y at the profile's corners (every profile
    point but those inside an arc)."""
    m = len(shape.profile)
    inside = set()
    for s, _mid, e in shape.arcs:
        inside.update(k % m for k in range(s + 1, e if e > s else e + m))
    corners = [i for i in range(m) if i not in inside]
    along = np.column_stack([corners, np.asarray(corners, dtype=np.int64) + m]).reshape(-1, 2)
    return np.vstack([ring_edges(0, m), ring_edges(m, m), along])


# ---------------------------------------------------------------- even ring spacing
def _straight_slots(sec, n: int) -> set[int]:
    """Ring edges (edge j joins samples j and j + 1) that are straight lines of `sec`: the
    sides of a rounded rectangle, on both sides of each axis sample."""
    if isinstance(sec, RoundedRect):
        q = n // 4
        return {j % n for k in range(4) for j in (k * q - 1, k * q)}
    return set()


def graded_fractions(length: float, h0: float, h1: float, ratio: float = GRADE_RATIO) -> np.ndarray:
    """Where to split a straight edge of `length` (as fractions) so that the gaps grow from
    `h0` (the spacing before its start) and `h1` (after its end) by `ratio` a step."""
    a, b, g0, g1 = 0.0, float(length), float(h0), float(h1)
    left, right = [], []
    while b - a >= (1 + ratio) * min(g0, g1):  # room for the next gap and one as large as the last
        if g0 <= g1:
            g0 *= ratio
            a += g0
            left.append(a)
        else:
            g1 *= ratio
            b -= g1
            right.append(b)
    return np.array(left + right[::-1]) / length


def _graded_rings(stack: Stack, rings: list[np.ndarray]) -> tuple[list[np.ndarray], np.ndarray]:
    """The rings with samples added along straight sides that meet much denser corners (the
    same slots in every ring, so that they still join by quads), and where each original
    sample went."""
    n = len(rings[0])
    straight = set(range(n))
    for run in stack.runs:
        for _, sec in run.stations:
            straight &= _straight_slots(sec, n)
    gap = np.linalg.norm(np.roll(rings[0], -1, axis=0) - rings[0], axis=1)
    splits = [graded_fractions(gap[j], gap[j - 1], gap[(j + 1) % n]) if j in straight else np.empty(0)
              for j in range(n)]
    where = np.r_[0, np.cumsum([1 + len(t) for t in splits])[:-1]]
    if where[-1] == n - 1:
        return rings, where
    out = []
    for r in rings:
        pieces = []
        for j, t in enumerate(splits):
            pieces += [r[j : j + 1], r[j] + t[:, None] * (r[(j + 1) % n] - r[j])]
        out.append(np.vstack(pieces))
    return out, where


def _stack_cage(stack: Stack, quad_mesh: QuadMesh) -> tuple[QuadMesh, np.ndarray]:
    rings = stack.rings()
    crease_rings, corners = _stack_rings(stack, rings)
    graded, where = _graded_rings(stack, rings)
    n = len(graded[0])
    edges = [ring_edges(j * n, n) for j in crease_rings]
    for r in range(len(graded) - 1):  # the lines through section corners
        for j in sorted(corners[r] & corners[r + 1]):
            edges.append(np.array([[r * n + where[j], (r + 1) * n + where[j]]]))
    return (quad_mesh if graded is rings else rings_to_mesh(graded)), np.vstack(edges)


def cage_mesh(shape, quad_mesh: QuadMesh) -> tuple[QuadMesh, np.ndarray]:
    """The cage's starting mesh (all its vertices on the CAD surface) and its crease edges
    ((m, 2) vertex pairs), for a shape and the quad mesh built from it."""
    if isinstance(shape, Stack):
        return _stack_cage(shape, quad_mesh)
    if isinstance(shape, Revolved):
        profile, joints = _graded_profile(shape)
        mesh = quad_mesh if len(profile) == len(shape.profile) else Revolved(profile).quad_mesh()
        n = len(shape.rings()[0])
        return mesh, np.vstack([ring_edges(j * n, n) for j in joints])
    if isinstance(shape, ExtrudedProfile):
        return quad_mesh, _extruded_creases(shape)
    raise SubdError(f"no subdivision cage for a shape of type {type(shape).__name__}; "
                    f"expected a Stack, a Revolved or an ExtrudedProfile")
