"""UV layouts of the catalog's quad meshes, made from the shapes' own structure (for textured
models: the product's printed label baked onto the parametric mesh).

Stacks and revolves: the side (the rings) unrolls around each ring by arc length (u, from a
seam at the ring sample nearest +Y: the back, which the views see least) and along the body by
the profile's arc length (v: the distance along each column of samples, from ring to ring); the
caps, and flat bands whose rings differ much in girth (the top of a dome, a shoulder, the step
under a cap), are projected planar from above or below, the bands next to a cap with it. A side
whose rings differ much in girth (a body and its neck) is cut between rings into several side
islands, each within SIDE_RATIO in girth, so that a texel covers about the same millimetres
everywhere. Extruded profiles: the strip around the profile (u by arc length from
the profile's first point, v along the extrusion) and the front and back faces, planar.

Inside an island the coordinates are normalised (fraction around, fraction up; a planar island
to its own extent). The islands' rectangles are sized at one texel density and packed into
the unit square with a gutter (`pack`). The plan (which rings make which island) and the
rectangles are made from a reference parameter set: by default the model's own (rectangles
fixed at an archetype's defaults spread the texel density by more than 2x on random parameter
sets of every archetype); given the parameters a product was first modelled with, a re-modelled
product's label point (fraction around, fraction up) lands on the same UV.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Mapping, Sequence, Union

import numpy as np

from catalog.errors import BuildError
from catalog.mesh import QuadMesh, UVLayout
from catalog.shape import ExtrudedProfile, Revolved, Stack, rings_to_mesh

# The texture the layout is made for: its side in texels, and the texels of padding around each
# island (twice that between two islands), so that bilinear filtering and the first mip-maps
# do not bleed one island into another.
ATLAS_PX = 2048
GUTTER_PX = 4
# Largest ratio of girths (the mean perimeters of its bands) inside one side island.
SIDE_RATIO = 1.6
# A band is projected planar (from above where it closes in going up, from below where it
# opens out) where it rises at most FLAT_SLOPE per mm of radial run all round and its rings'
# perimeters differ by PLANAR_RATIO or more (a dome's top, a shoulder, a step under a cap):
# unrolled around, its inner ring would take the outer one's width in the texture.
FLAT_SLOPE = 1.5
PLANAR_RATIO = 1.5
#: What a layout may be made from (`model_layout`): None (the model's own parameters),
#: "defaults" (its archetype's defaults) or a parameter set of its archetype.
Reference = Union[None, str, Mapping[str, float]]


MAPPING = {"side": "around by arc length, up by the profile's arc length", "above": "planar from above",
           "below": "planar from below"}


@dataclass(frozen=True)
class RingPlan:
    """Which bands of a stack or revolve (band j joins full-detail rings j and j + 1) make which
    island, bottom to top: (name, kind, j0, j1), bands [j0, j1); kind 'side' (unrolled around)
    or 'above' or 'below' (projected planar from there). The bottom cap joins the first island,
    'bottom', the top cap the last, 'top' (islands of no bands where the end bands do not face
    that way); the largest side island is 'side', further ones 'side_1', ..., planar ones
    between 'top_1', ... and 'bottom_1', ..., each counted from the bottom."""

    rings: int
    islands: tuple[tuple[str, str, int, int], ...]

    def boundaries(self) -> list[int]:
        """The rings that bound islands: every detail level keeps them."""
        return sorted({j for _, _, j0, j1 in self.islands for j in (j0, j1)})

    def island_of_band(self, j: int) -> tuple[str, str]:
        for name, kind, j0, j1 in self.islands:
            if j0 <= j < j1:
                return name, kind
        raise ValueError(f"band {j} is in no island")


@dataclass(frozen=True)
class _Bands:
    """Measures of the bands between consecutive rings (full detail)."""

    perimeter: np.ndarray   # (R,) of each ring, mm
    area: np.ndarray        # (R - 1,) of each band, mm^2
    length: np.ndarray      # (R - 1,) distance along the surface between the rings, mm
    closes_up: np.ndarray   # (R - 1,) bool: flat, and the upper ring lies inside the lower one
    opens_up: np.ndarray    # (R - 1,) bool: flat, and the lower ring lies inside the upper one


def _perimeter(ring: np.ndarray) -> float:
    return float(np.linalg.norm(np.roll(ring, -1, axis=0) - ring, axis=1).sum())


def _bands(rings: Sequence[np.ndarray]) -> _Bands:
    r = np.stack([np.asarray(x, float) for x in rings])
    perim = np.array([_perimeter(x) for x in r])
    a, b = r[:-1], r[1:]
    a1, b1 = np.roll(a, -1, axis=1), np.roll(b, -1, axis=1)
    # each quad (a_i, a_i1, b_i1, b_i) as the mesh splits it
    area = 0.5 * (np.linalg.norm(np.cross(a1 - a, b1 - a), axis=2) + np.linalg.norm(np.cross(b1 - a, b - a), axis=2))
    area = area.sum(axis=1)
    length = area / np.maximum((perim[:-1] + perim[1:]) / 2, 1e-12)
    dr = np.hypot(b[..., 0], b[..., 1]) - np.hypot(a[..., 0], a[..., 1])
    flat = np.all(np.abs(b[..., 2] - a[..., 2]) <= FLAT_SLOPE * np.abs(dr), axis=1)  # flat all round
    flat &= np.maximum(perim[:-1], perim[1:]) >= PLANAR_RATIO * np.minimum(perim[:-1], perim[1:])
    return _Bands(perim, area, length, flat & np.all(dr < 0, axis=1), flat & np.all(dr > 0, axis=1))


def _columns(full: Sequence[np.ndarray], plan: RingPlan) -> dict[int, dict[str, np.ndarray]]:
    """v of each sample of each full-detail ring in each side island it bounds: the share of
    the island's length that its column (the same sample up through the rings) has below it."""
    r = np.stack([np.asarray(x, float) for x in full])
    step = np.linalg.norm(r[1:] - r[:-1], axis=2)  # (R - 1, n): along each column
    out: dict[int, dict[str, np.ndarray]] = {}
    for name, kind, j0, j1 in plan.islands:
        if kind != "side":
            continue
        cum = np.vstack([np.zeros(r.shape[1]), np.cumsum(step[j0:j1], axis=0)])
        for j in range(j0, j1 + 1):
            out.setdefault(j, {})[name] = cum[j - j0] / np.maximum(cum[-1], 1e-12)
    return out


def _split_girth(girth: np.ndarray, j0: int, j1: int) -> list[tuple[int, int]]:
    """Bands [j0, j1) cut into runs whose girths lie within SIDE_RATIO of each other."""
    out, start, lo, hi = [], j0, girth[j0], girth[j0]
    for j in range(j0 + 1, j1):
        lo2, hi2 = min(lo, girth[j]), max(hi, girth[j])
        if hi2 / lo2 > SIDE_RATIO:
            out.append((start, j))
            start, lo2, hi2 = j, girth[j], girth[j]
        lo, hi = lo2, hi2
    return out + [(start, j1)]


def plan_rings(rings: Sequence[np.ndarray]) -> RingPlan:
    """The island plan of a stack's or revolve's full-detail rings: flat bands that close in
    going up (or open out) are seen from above (below); runs of the others are side islands,
    cut where their girth changes by more than SIDE_RATIO."""
    b = _bands(rings)
    nb = len(rings) - 1
    runs: list[list] = []
    for j in range(nb):
        kind = "below" if b.opens_up[j] else "above" if b.closes_up[j] else "side"
        if runs and runs[-1][0] == kind:
            runs[-1][2] = j + 1
        else:
            runs.append([kind, j, j + 1])
    girth = (b.perimeter[:-1] + b.perimeter[1:]) / 2
    pieces = []
    for kind, j0, j1 in runs:
        pieces += [("side", a, c) for a, c in _split_girth(girth, j0, j1)] if kind == "side" else [(kind, j0, j1)]
    if pieces[0][0] != "below":
        pieces.insert(0, ("below", 0, 0))
    if pieces[-1][0] != "above":
        pieces.append(("above", nb, nb))
    sides = [i for i, p in enumerate(pieces) if p[0] == "side"]
    main = max(sides, key=lambda i: (b.area[pieces[i][1]:pieces[i][2]].sum(), -i)) if sides else None
    count = {"side": 0, "above": 0, "below": 0}
    islands = []
    for i, (kind, j0, j1) in enumerate(pieces):
        if i == 0 or i == len(pieces) - 1 or i == main:
            name = "bottom" if i == 0 else "top" if i == len(pieces) - 1 else "side"
        else:
            count[kind] += 1
            name = f"{ {'side': 'side', 'above': 'top', 'below': 'bottom'}[kind]}_{count[kind]}"
        islands.append((name, kind, j0, j1))
    return RingPlan(len(rings), tuple(islands))


def _extent(points: np.ndarray) -> tuple[float, float, float, float]:
    lo, hi = points.min(axis=0), points.max(axis=0)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def _ring_islands(full: Sequence[np.ndarray], plan: RingPlan) -> list[tuple[str, tuple[float, float]]]:
    """(name, (width, height) mm) of each island of a plan: a planar island its extent, a
    side island its mean girth (weighted by area) by its length along the profile."""
    b = _bands(full)
    out = []
    for name, kind, j0, j1 in plan.islands:
        if kind == "side":
            h = float(b.length[j0:j1].sum())
            out.append((name, (float(b.area[j0:j1].sum()) / h, h)))
        else:
            x0, y0, x1, y1 = _extent(np.vstack(full[j0:j1 + 1])[:, :2])
            out.append((name, (x1 - x0, y1 - y0)))
    return out


def _profile_islands(shape: ExtrudedProfile) -> list[tuple[str, tuple[float, float]]]:
    p = np.asarray(shape.profile, float)
    x0, z0, x1, z1 = _extent(p)
    return [("side", (_perimeter(p), float(shape.depth))), ("front", (x1 - x0, z1 - z0)), ("back", (x1 - x0, z1 - z0))]


@dataclass(frozen=True)
class Layout:
    """A shape's island plan (None for extruded profiles) and rectangles by island name."""

    plan: RingPlan | None
    rects: dict[str, tuple[float, float, float, float]]


def make_layout(shape, full: Sequence[np.ndarray] | None = None) -> Layout:
    """Plan and rectangles made from this shape itself (its own parameters); `full`: its
    full-detail rings, where already made."""
    if isinstance(shape, ExtrudedProfile):
        plan, islands = None, _profile_islands(shape)
    elif isinstance(shape, (Stack, Revolved)):
        full = shape.rings() if full is None else full
        plan = plan_rings(full)
        islands = _ring_islands(full, plan)
    else:
        raise TypeError(f"no UV layout for a {type(shape).__name__}")
    rects = pack([size for _, size in islands])
    return Layout(plan, {name: rect for (name, _), rect in zip(islands, rects)})


@lru_cache(maxsize=256)
def _archetype_layout(code: str, rotational: bool, params: tuple | None) -> Layout:
    from catalog.registry import get  # the registry loads the families, which import catalog.shape

    arch = get(code)
    return make_layout(arch.build(None if params is None else dict(params), rotational=rotational).shape)


def model_layout(model, reference: Reference = None, full: Sequence[np.ndarray] | None = None) -> Layout:
    """The layout of a model's meshes, made from its own shape, or with `reference` ("defaults"
    or a parameter set of its archetype, e.g. the one the product was first modelled with) the
    plan and rectangles of the model built from that, where that plan fits the model's rings
    (revolves of measured profiles always use their own). `full`: the model's full-detail
    rings, where already made."""
    if reference is None or model.archetype is None:
        return make_layout(model.shape, full)
    if isinstance(reference, str):
        if reference != "defaults":
            raise BuildError(f"a UV reference is 'defaults' or a parameter set, got '{reference}'")
        params = None
    else:
        params = tuple(sorted((str(k), float(v)) for k, v in model.archetype.validate(reference, model.rotational).items()))
    ref = _archetype_layout(model.code, bool(model.rotational), params)
    if ref.plan is None:
        return ref
    full = model.shape.rings() if full is None else full
    return ref if ref.plan.rings == len(full) else make_layout(model.shape, full)


def textured_mesh(model, detail: int = 0, reference: Reference = None) -> QuadMesh:
    """The model's quad mesh at a detail level with its UV layout (`model_layout`; computed on
    first use for the full mesh from its own parameters; every level shares the islands and
    rectangles, so LODs share one texture)."""
    shape = model.shape
    if detail == 0 and reference is None:
        mesh = shape.quad_mesh()
        return mesh.defer_uvs(lambda: _uv_layout(mesh, model, None, 0))
    return _uv_layout(None, model, reference, detail)


def _uv_layout(mesh: QuadMesh | None, model, reference: Reference, detail: int):
    """The UV layout of `mesh` (the model's full mesh), or (mesh None) the mesh of a detail
    level with its layout."""
    shape = model.shape
    if isinstance(shape, ExtrudedProfile):
        layout = model_layout(model, reference)
        ids = shape.point_ids(detail)
        if mesh is not None:
            return profile_uvs(mesh, shape, ids, layout.rects)
        lod = shape.quad_mesh(detail)
        return lod.set_uvs(profile_uvs(lod, shape, ids, layout.rects))
    full = shape.rings()
    layout = model_layout(model, reference, full)
    keep = layout.plan.boundaries()
    if mesh is not None:
        return ring_uvs(mesh, full, list(range(len(full))), full, layout)
    rings, ids = shape.rings_at(detail, keep)
    lod = rings_to_mesh(rings)
    return lod.set_uvs(ring_uvs(lod, rings, ids, full, layout))


class _Builder:
    """UVs allocated per (island, key), faces' UV indices and islands' faces."""

    def __init__(self, rects: dict[str, tuple[float, float, float, float]]):
        self.rects = rects
        self.index: dict[tuple, int] = {}
        self.uvs: list[tuple[float, float]] = []
        self.faces: dict[str, list[int]] = {}
        self.mapping: dict[str, str] = {}

    def corner(self, island: str, key, st: tuple[float, float]) -> int:
        """The UV index of a corner: `st` normalised in the island, mapped into its rectangle."""
        k = (island, key)
        i = self.index.get(k)
        if i is None:
            u0, v0, u1, v1 = self.rects[island]
            s, t = min(max(st[0], 0.0), 1.0), min(max(st[1], 0.0), 1.0)
            i = self.index[k] = len(self.uvs)
            self.uvs.append((u0 + s * (u1 - u0), v0 + t * (v1 - v0)))
        return i

    def add_face(self, island: str, face: int, mapping: str) -> None:
        self.faces.setdefault(island, []).append(face)
        self.mapping.setdefault(island, mapping)

    def layout(self, face_uvs: list[list[int]], order: Sequence[str]) -> UVLayout:
        islands = [{"name": n, "rect": tuple(self.rects[n]), "faces": self.faces[n], "mapping": self.mapping[n]}
                   for n in order if n in self.faces]
        return UVLayout(np.array(self.uvs, dtype=float).reshape(-1, 2), face_uvs, islands)


def seam_index(ring: np.ndarray) -> int:
    """The sample of a ring nearest the +Y direction (the first of two equally near)."""
    off = np.abs(np.angle(np.exp(1j * (np.arctan2(ring[:, 1], ring[:, 0]) - np.pi / 2))))
    return int(np.argmin(np.round(off, 9)))


def _around(ring: np.ndarray, full: np.ndarray, s: int, s_full: int) -> np.ndarray:
    """u of each sample of `ring`: the fraction of the arc length of the full-detail ring
    `full` from its seam sample `s_full`, counter-clockwise (the ring's seam sample `s` is 0)."""
    seg = np.roll(full, -1, axis=0)[:, :2] - full[:, :2]
    length = np.linalg.norm(seg, axis=1)
    cum = np.r_[0.0, np.cumsum(length)]
    if ring.shape == full.shape and np.array_equal(ring, full):
        pos = cum[:-1]
    else:  # a coarser ring: each sample's nearest point on the full-detail ring
        d = ring[:, None, :2] - full[None, :, :2]
        t = np.clip(np.einsum("ijk,jk->ij", d, seg) / np.maximum(length**2, 1e-24), 0.0, 1.0)
        dist = np.linalg.norm(d - t[..., None] * seg[None], axis=2)
        j = np.argmin(dist, axis=1)
        pos = cum[j] + t[np.arange(len(ring)), j] * length[j]
    u = ((pos - cum[s_full]) / cum[-1]) % 1.0
    u[s] = 0.0
    if np.any(np.diff(np.roll(u, -s)) <= 0):  # fall back on the ring's own arc length
        own = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(np.roll(ring, -s, axis=0)[:, :2], axis=0), axis=1))]
        u = np.roll(own / (own[-1] + np.linalg.norm(ring[s - 1, :2] - ring[s, :2])), s)
    return u


def _side_coords(rings, ids, full, plan: RingPlan, s: int, s_full: int):
    """u of each ring's samples, and v of each ring's samples in each side island it bounds
    (rings coarser than full detail read v off the full-detail columns at their u)."""
    u = [_around(np.asarray(r, float), np.asarray(full[j], float), s, s_full) for r, j in zip(rings, ids)]
    cols = _columns(full, plan)
    v: list[dict[str, np.ndarray]] = []
    for k, j in enumerate(ids):
        ring = np.asarray(rings[k], float)
        if ring.shape == full[j].shape and np.array_equal(ring, full[j]):
            v.append(cols.get(j, {}))
            continue
        u_full = _around(np.asarray(full[j], float), np.asarray(full[j], float), s_full, s_full)
        v.append({name: np.interp(u[k], u_full, col, period=1.0) for name, col in cols.get(j, {}).items()})
    return u, v


def ring_uvs(mesh: QuadMesh, rings: Sequence[np.ndarray], ids: Sequence[int], full: Sequence[np.ndarray],
             layout: Layout) -> UVLayout:
    """The UVs of a mesh made by `rings_to_mesh(rings)`, `ids` the rings' indices among the
    full-detail rings `full` (every plan boundary among them)."""
    plan = layout.plan
    n, nr = len(rings[0]), len(rings)
    wide = int(np.argmax([_perimeter(r) for r in rings]))
    s, s_full = seam_index(rings[wide]), seam_index(full[ids[wide]])
    u, v = _side_coords(rings, ids, full, plan, s, s_full)
    boxes = {name: (kind, _extent(np.vstack(full[j0:j1 + 1])[:, :2])) for name, kind, j0, j1 in plan.islands if kind != "side"}
    build = _Builder(layout.rects)
    verts = mesh.vertices

    def planar(name: str, face: int) -> list[int]:
        kind, (x0, y0, x1, y1) = boxes[name]
        build.add_face(name, face, MAPPING[kind])
        out = []
        for vi in mesh.faces[face]:
            x, y = verts[vi, 0], verts[vi, 1]
            t = (y - y0) if kind == "above" else (y1 - y)
            out.append(build.corner(name, vi, ((x - x0) / max(x1 - x0, 1e-12), t / max(y1 - y0, 1e-12))))
        return out

    face_uvs: list[list[int]] = []
    for k in range(nr - 1):
        name, kind = plan.island_of_band(ids[k])
        for i in range(n):
            f = k * n + i
            if kind != "side":
                face_uvs.append(planar(name, f))
                continue
            i1 = (i + 1) % n
            corners = [(k, i, False), (k, i1, i1 == s), (k + 1, i1, i1 == s), (k + 1, i, False)]
            face_uvs.append([build.corner(name, (kk * n + ii, wrap), (1.0 if wrap else u[kk][ii], v[kk][name][ii]))
                             for kk, ii, wrap in corners])
            build.add_face(name, f, MAPPING["side"])
    first_cap = (nr - 1) * n
    n_cap = (len(mesh.faces) - first_cap) // 2
    for f in range(first_cap, len(mesh.faces)):
        face_uvs.append(planar(plan.islands[0][0] if f < first_cap + n_cap else plan.islands[-1][0], f))
    return build.layout(face_uvs, [name for name, *_ in plan.islands])


def profile_uvs(mesh: QuadMesh, shape: ExtrudedProfile, ids: Sequence[int], rects) -> UVLayout:
    """The UVs of an extruded profile's mesh, `ids` the profile points it keeps."""
    full = np.asarray(shape.profile, float)
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.roll(full, -1, axis=0) - full, axis=1))]
    u_of = cum[np.asarray(ids)] / cum[-1]
    m = len(ids)
    x0, z0, x1, z1 = _extent(full)
    w, h = max(x1 - x0, 1e-12), max(z1 - z0, 1e-12)
    build = _Builder(rects)
    verts = mesh.vertices
    face_uvs: list[list[int]] = []
    for i in range(m):
        i1 = (i + 1) % m
        corners = [(i, 1.0, False), (m + i, 0.0, False), (m + i1, 0.0, i1 == 0), (i1, 1.0, i1 == 0)]
        face_uvs.append([build.corner("side", (vi, wrap), (1.0 if wrap else u_of[vi % m], t)) for vi, t, wrap in corners])
        build.add_face("side", i, "around the profile by arc length, along the extrusion")
    n_cap = (len(mesh.faces) - m) // 2
    for f in range(m, len(mesh.faces)):
        name = "front" if f < m + n_cap else "back"
        corners = []
        for vi in mesh.faces[f]:
            x, z = verts[vi, 0], verts[vi, 2]
            corners.append(build.corner(name, vi, ((x - x0) / w if name == "front" else (x1 - x) / w, (z - z0) / h)))
        face_uvs.append(corners)
        build.add_face(name, f, "planar from the front (-Y)" if name == "front" else "planar from the back (+Y)")
    return build.layout(face_uvs, ["side", "front", "back"])


def _shelves(sizes: Sequence[tuple[float, float]], scale: float, gutter: float) -> list[tuple[float, float]] | None:
    """Lower-left corners of the islands' cells (each island at `scale`, `gutter` around it)
    on shelves, tallest first, each into the first shelf with room; None where they do not fit."""
    cells = [(w * scale + 2 * gutter, h * scale + 2 * gutter) for w, h in sizes]
    shelves: list[list[float]] = []  # [y, height, used width]
    pos: list[tuple[float, float]] = [(0.0, 0.0)] * len(cells)
    for i in sorted(range(len(cells)), key=lambda i: (-cells[i][1], i)):
        w, h = cells[i]
        shelf = next((sh for sh in shelves if sh[2] + w <= 1.0), None)
        if shelf is None:
            y = shelves[-1][0] + shelves[-1][1] if shelves else 0.0
            if y + h > 1.0 or w > 1.0:
                return None
            shelf = [y, h, 0.0]
            shelves.append(shelf)
        pos[i] = (shelf[2], shelf[0])
        shelf[2] += w
    return pos


def pack(sizes: Sequence[tuple[float, float]], atlas_px: int = ATLAS_PX,
         gutter_px: int = GUTTER_PX) -> list[tuple[float, float, float, float]]:
    """Rectangles (u0, v0, u1, v1) in the unit square for islands of these (width, height),
    mm: all at one scale (UV units per mm: one texel density), the largest at which they fit on
    shelves (rows, or columns where those fit larger) with `gutter_px` texels around each."""
    g = gutter_px / atlas_px
    sizes = [(max(float(w), 1e-9), max(float(h), 1e-9)) for w, h in sizes]
    best: tuple[float, list | None, bool] = (-1.0, None, False)
    for transpose in (False, True):
        dims = [(h, w) if transpose else (w, h) for w, h in sizes]
        lo, hi = 0.0, 1.0 / max(max(d) for d in dims)
        for _ in range(60):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if _shelves(dims, mid, g) is not None else (lo, mid)
        if lo > best[0] * (1 + 1e-9):
            best = (lo, _shelves(dims, lo, g), transpose)
    s, pos, transpose = best
    out = []
    for (x, y), (w, h) in zip(pos, sizes):
        x, y = (y, x) if transpose else (x, y)
        out.append((x + g, y + g, x + g + w * s, y + g + h * s))
    return out


def texel_density(mesh: QuadMesh, atlas_px: int = ATLAS_PX) -> tuple[np.ndarray, np.ndarray]:
    """For each face of a mesh with UVs: mm per texel (the square root of its 3D area over its
    area in texels, on an `atlas_px` texture) and its 3D area, mm^2."""
    tri, tuv, fid = mesh.triangles(), mesh.uv_triangles(), mesh.triangle_faces()
    p, q = mesh.vertices[tri], mesh.uvs[tuv] * atlas_px
    a3 = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    d1, d2 = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
    a2 = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    area3 = np.bincount(fid, a3, minlength=len(mesh.faces))
    area2 = np.bincount(fid, a2, minlength=len(mesh.faces))
    return np.sqrt(area3 / np.maximum(area2, 1e-30)), area3


def label_uv(island: dict, s: float, t: float) -> np.ndarray:
    """The UV of the point (s, t) normalised in an island (fraction around and up for a side,
    of the extent for a planar island)."""
    u0, v0, u1, v1 = island["rect"]
    return np.array([u0 + s * (u1 - u0), v0 + t * (v1 - v0)])


def density_spread(mesh: QuadMesh, atlas_px: int = ATLAS_PX) -> float:
    """Largest over smallest texel density (mm per texel, from each face's 3D and UV areas)
    over the mesh's faces, leaving out degenerate ones (3D area under 1e-6 of the largest)."""
    mm, area = texel_density(mesh, atlas_px)
    ok = area > 1e-6 * area.max()
    return float(mm[ok].max() / mm[ok].min())
