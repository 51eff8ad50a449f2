"""Worn boxes: the catalog's boxes as real cartons come to the station.

A catalog box is exact: flat faces, straight vertical edges, sharp rims. A carton that has been
filled, shipped and handled is not, and its scan shows it (the YCB cracker box: one face caved
8 mm at mid-height and bowed out near the top over a 60 mm depth, the whole side view S-shaped;
rims rounded by 2-4 mm). `worn_box` deforms a family-02 mesh the way cardboard deforms:

- every vertical face moves along its normal by its own smooth function of height (its two
  vertical edges with it: the carton's depth and its centre change with height), made of the
  first three harmonics over the height;
- every vertical face bows out or caves in between its edges (zero at them), its deepest point
  off the middle by a random amount;
- the top bows up or sags a little;
- the top and bottom rims are rounded.

How far depends on the first level. Family 0202 (rectangular profiles joined by a smooth loft:
the carton whose faces bulge) takes the full deformation (`STRONG`): a real bulging carton is
exactly such a loft, with unequal faces. Family 0201 (one rectangular profile extruded) takes
each move at most `MILD` of the catalog's least visible feature (`catalog.params.visible_mm` of
its largest size), a side's face move and bow together at most twice that: a sharp box that has
been handled is still a sharp box, and no deformation may give it another archetype's feature
(a taper, a bulge, a lid: each moves the outline by the visible size at least). The rims are
rounded in both (no archetype is told by its rims).
"""
from __future__ import annotations

import numpy as np
import trimesh

STRONG_FACE = 0.10    # 0202: largest move of a vertical face (with its edges), share of the smaller side
STRONG_BULGE = 0.06   # 0202: largest bow of a face between its edges, share of the smaller side
STRONG_TOP = 0.05     # 0202: largest rise of the top, share of the smaller side
MILD = 0.3            # 0201: every move at most this share of the least visible feature
RIM_MM = 4.0          # largest radius of the rounded rims
RIM_SHARE = 0.12      # ... and at most this share of the smaller side
SUBDIVIDE = 40       # edges split to at most the largest extent over this many


def _smooth(rng: np.random.Generator, t: np.ndarray) -> np.ndarray:
    """A random smooth function of height t in [0, 1] (harmonics 1-3, falling as 1/k, a random
    constant too), scaled to a largest magnitude of 1."""
    k = np.arange(1, 4)
    c = rng.normal(0.0, 1.0, (2, 3)) / k
    g = c[0] @ np.sin(np.outer(k, np.pi * t)) + c[1] @ np.cos(np.outer(k, np.pi * t)) + rng.normal(0.0, 0.5)
    return g / max(float(np.abs(g).max()), 1e-9)


def _bump(s: np.ndarray, lopside: float) -> np.ndarray:
    """A bow over s in [-1, 1]: 0 at both ends, largest near s = lopside / 3, at most 1."""
    b = np.clip((1.0 - s ** 2) * (1.0 + lopside * s), 0.0, None)
    return b / max(float(b.max()), 1e-9) if b.size else b


def worn_box(mesh: trimesh.Trimesh, rng: np.random.Generator, strong: bool) -> trimesh.Trimesh:
    """The box `mesh` (plate frame: standing on z = 0, its width along X, depth along Y) deformed
    like a handled carton (module docstring); `strong` for the bulging cartons (0202), else
    within `MILD` of the least visible feature."""
    from catalog.params import visible_mm

    lo, hi = np.asarray(mesh.bounds, float)
    ext = hi - lo
    if ext[2] <= 0 or min(ext[:2]) <= 0:
        raise ValueError(f"a worn box needs a solid mesh, got extents {ext.round(2).tolist()} mm")
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=float(ext.max()) / SUBDIVIDE,
                                            max_iter=16)
    c = (lo + hi) / 2
    a, b, h = ext[0] / 2, ext[1] / 2, ext[2]
    side = 2 * min(a, b)
    P = np.asarray(v, float) - [c[0], c[1], lo[2]]
    u, w, t = P[:, 0] / a, P[:, 1] / b, np.clip(P[:, 2] / h, 0.0, 1.0)
    if strong:
        face, bulge, top = STRONG_FACE * side, STRONG_BULGE * side, STRONG_TOP * side
    else:
        face = bulge = top = MILD * visible_mm(float(ext.max()))
    out = P.copy()
    for axis, across, along in ((0, w, u), (1, u, w)):
        for sgn in (1.0, -1.0):
            # the face and its edges, by a smooth function of height; shared out linearly across
            # the section so that the opposite face stays where its own function puts it
            d = rng.uniform(0.0, face) * _smooth(rng, t)
            out[:, axis] += sgn * d * np.clip((1.0 + sgn * along) / 2, 0.0, 1.0)
            # the face's bow between its vertical edges, largest at some height
            amp = rng.uniform(-0.5, 1.0) * bulge
            g = rng.uniform(0.7, 1.4)
            out[:, axis] += sgn * amp * _bump(across, rng.uniform(-0.6, 0.6)) * np.sin(np.pi * t ** g) \
                * np.clip(sgn * along, 0.0, 1.0) ** 2
    # the top bows up or sags (most near the top face, nothing at the bottom)
    out[:, 2] += rng.uniform(-0.3, 1.0) * top * _bump(u, rng.uniform(-0.4, 0.4)) * _bump(w, rng.uniform(-0.4, 0.4)) \
        * t ** 8
    # rounded rims: within r of the top or bottom the section shrinks by the quarter circle's inset
    r_max = min(RIM_MM, RIM_SHARE * side)
    for r, dz in ((rng.uniform(0.0, r_max), h - P[:, 2]), (rng.uniform(0.0, r_max), P[:, 2])):
        near = dz < r
        inset = np.zeros(len(P))
        inset[near] = r - np.sqrt(np.clip(r ** 2 - (r - dz[near]) ** 2, 0.0, None))
        out[:, 0] *= 1.0 - inset / a
        out[:, 1] *= 1.0 - inset / b
    m = trimesh.Trimesh(out + [c[0], c[1], 0.0], f, process=True)
    m.apply_translation([0.0, 0.0, -float(m.bounds[0, 2])])
    return m
