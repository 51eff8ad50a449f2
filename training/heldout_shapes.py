"""Not-catalogable products of kinds the classifier was never trained on.

The training's negative class (`training.shapes.KINDS`: blobs, jugs, cans with a spout, trigger
sprayers, figurines, animals, tool-like L shapes) is what the catalogable stage learnt to refuse.
These kinds are held out of every training and calibration set, so a benchmark that captures
them measures how the station treats a shape it has never seen: cups with a handle, toy cars,
dumbbells, bath ducks, star-shaped prisms, ring-stacker toys and bananas. Sizes in mm, product
frame (base on z = 0), each drawn from ``rng``.

Only benchmarks and tests import this module: `training.shapes.negative`, which the training sets draw
from, never returns one of these kinds.
"""
from __future__ import annotations

import numpy as np
import trimesh
from trimesh.transformations import rotation_matrix

from training.shapes import _box, _capsule, _cyl, _on_plate

HELD_OUT_KINDS = ("mug", "toy_car", "dumbbell", "duck", "star", "ring_stacker", "banana")


def _turned(parts: list[trimesh.Trimesh], rng: np.random.Generator) -> trimesh.Trimesh:
    """The parts joined, turned about Z by a random angle and set on the plate."""
    m = trimesh.util.concatenate(parts)
    m.apply_transform(rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 0, 1]))
    return _on_plate(m)


def _disc(r: float, width: float, axis: str, at, sections: int) -> trimesh.Trimesh:
    """A cylinder of radius ``r`` and ``width`` lying with its axis along X or Y, centred on ``at``."""
    d = _cyl(r, width, at=(0, 0, -width / 2), sections=sections)
    d.apply_transform(rotation_matrix(np.pi / 2, [1, 0, 0] if axis == "y" else [0, 1, 0]))
    d.apply_translation(at)
    return d


def mug(rng: np.random.Generator) -> trimesh.Trimesh:
    """A cup with a ring handle: short and wide, the handle as tall as half the cup."""
    r, h = rng.uniform(32, 50), rng.uniform(70, 120)
    top = r * rng.uniform(1.0, 1.15)
    prof = np.array([[0.0, 0.0], [r, 0.0], [top, h], [0.0, h]])
    body = trimesh.creation.revolve(prof, sections=48)
    R = h * rng.uniform(0.22, 0.32)
    t = rng.uniform(4, 8)
    handle = trimesh.creation.torus(major_radius=R, minor_radius=t, major_sections=32, minor_sections=10)
    handle.apply_transform(rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([(r + top) / 2 + R * rng.uniform(0.45, 0.7), 0, h * rng.uniform(0.45, 0.6)])
    return _turned([body, handle], rng)


def toy_car(rng: np.random.Generator) -> trimesh.Trimesh:
    """A body, a cabin and four wheels."""
    L, W = rng.uniform(90, 200), rng.uniform(40, 80)
    wr = rng.uniform(0.12, 0.2) * L
    bh = rng.uniform(0.25, 0.4) * L
    parts = [_box([L, W * 0.9, bh], at=(0, 0, wr * 0.8))]
    parts.append(_box([L * rng.uniform(0.4, 0.6), W * 0.8, bh * rng.uniform(0.6, 1.0)],
                      at=(rng.uniform(-0.15, 0.1) * L, 0, wr * 0.8 + bh)))
    for x in (-L * 0.32, L * 0.32):
        for y in (-W / 2, W / 2):
            parts.append(_disc(wr, rng.uniform(8, 14), "y", (x, y, wr), sections=24))
    return _turned(parts, rng)


def dumbbell(rng: np.random.Generator) -> trimesh.Trimesh:
    """Two discs joined by a bar, lying on the plate."""
    L = rng.uniform(120, 260)
    R = rng.uniform(30, 60)
    disc_w = rng.uniform(15, 40)
    parts = [_capsule(rng.uniform(8, 15), L, [-L / 2, 0, R], [L / 2, 0, R])]
    for x in (-L / 2, L / 2 - disc_w):
        parts.append(_disc(R, disc_w, "x", (x + disc_w / 2, 0, R), sections=32))
    return _turned(parts, rng)


def duck(rng: np.random.Generator) -> trimesh.Trimesh:
    """A bath duck: an ellipsoid body, a head in front and a flat beak."""
    s = rng.uniform(0.7, 1.5)
    body = trimesh.creation.icosphere(subdivisions=3)
    body.apply_scale([50 * s, 38 * s, 30 * s])
    body.apply_translation([0, 0, 30 * s])
    head = trimesh.creation.icosphere(subdivisions=3, radius=22 * s)
    head.apply_translation([28 * s, 0, 72 * s])
    beak = trimesh.creation.icosphere(subdivisions=2)
    beak.apply_scale([16 * s, 10 * s, 4 * s])
    beak.apply_translation([52 * s, 0, 68 * s])
    tail = _capsule(8 * s, 20 * s, [-40 * s, 0, 40 * s], [-55 * s, 0, 55 * s])
    return _turned([body, head, beak, tail], rng)


def star(rng: np.random.Generator) -> trimesh.Trimesh:
    """A star-shaped prism (a box of biscuits or a toy block), standing or lying."""
    n = int(rng.integers(5, 9))
    ro = rng.uniform(40, 90)
    ri = ro * rng.uniform(0.4, 0.65)
    a = np.arange(2 * n) * np.pi / n
    rad = np.where(np.arange(2 * n) % 2 == 0, ro, ri)
    ring = np.c_[rad * np.cos(a), rad * np.sin(a)]
    h = rng.uniform(20, 160)
    # the outline is star-shaped about its centre: each cap is a fan from the centre
    k = len(ring)
    verts = np.vstack([[0, 0, 0], [0, 0, h], np.c_[ring, np.zeros(k)], np.c_[ring, np.full(k, h)]])
    i = np.arange(k)
    j = (i + 1) % k
    faces = np.vstack([np.c_[np.zeros(k, int), 2 + j, 2 + i], np.c_[np.ones(k, int), 2 + k + i, 2 + k + j],
                       np.c_[2 + i, 2 + j, 2 + k + j], np.c_[2 + i, 2 + k + j, 2 + k + i]])
    m = trimesh.Trimesh(verts, faces, process=True)
    m.fix_normals()
    if rng.random() < 0.4:   # lying on a side
        m.apply_transform(rotation_matrix(np.pi / 2, [1, 0, 0]))
    m.apply_transform(rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 0, 1]))
    return _on_plate(m)


def ring_stacker(rng: np.random.Generator) -> trimesh.Trimesh:
    """A toy of rings of shrinking size on a peg, the rings a little off the axis."""
    base_r = rng.uniform(35, 60)
    parts = [_cyl(base_r, rng.uniform(8, 14), sections=40)]
    z = parts[0].bounds[1][2]
    k = int(rng.integers(3, 6))
    peg_r = base_r * 0.25
    for i in range(k):
        R = base_r * (1 - 0.55 * i / k)
        t = rng.uniform(6, 12)
        ring = trimesh.creation.torus(major_radius=max(R - t, peg_r + t * 0.5), minor_radius=t,
                                      major_sections=40, minor_sections=12)
        ring.apply_translation([rng.uniform(-3, 3), rng.uniform(-3, 3), z + t])
        parts.append(ring)
        z += 2 * t
    parts.append(_cyl(peg_r, z + 15 - parts[0].bounds[1][2], at=(0, 0, parts[0].bounds[1][2]), sections=24))
    ball = trimesh.creation.icosphere(subdivisions=2, radius=peg_r * 1.6)
    ball.apply_translation([0, 0, z + 15])
    parts.append(ball)
    return _on_plate(trimesh.util.concatenate(parts))


def banana(rng: np.random.Generator) -> trimesh.Trimesh:
    """A curved fruit lying on the plate: capsules along an arc, thinner at the ends."""
    R = rng.uniform(80, 160)
    span = np.radians(rng.uniform(50, 90))
    r0 = rng.uniform(14, 22)
    n = 8
    th = np.linspace(-span / 2, span / 2, n + 1)
    pts = np.c_[R * np.sin(th), R * (1 - np.cos(th)), np.zeros(n + 1)]
    parts = []
    for i in range(n):
        u = (i + 0.5) / n
        r = r0 * (0.55 + 0.45 * np.sin(np.pi * u))
        parts.append(_capsule(r, 1.0, pts[i] + [0, 0, r0], pts[i + 1] + [0, 0, r0]))
    return _turned(parts, rng)


BUILDERS = {"mug": mug, "toy_car": toy_car, "dumbbell": dumbbell, "duck": duck, "star": star,
            "ring_stacker": ring_stacker, "banana": banana}


def held_out(rng: np.random.Generator, kind: str) -> trimesh.Trimesh:
    """One random product of held-out ``kind``."""
    if kind not in BUILDERS:
        raise KeyError(f"unknown held-out shape kind '{kind}', expected one of {', '.join(HELD_OUT_KINDS)}")
    return BUILDERS[kind](rng)
