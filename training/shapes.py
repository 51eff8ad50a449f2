"""Products that fit no archetype (the negative class of the first stage).

Asymmetric and free-form shapes built from trimesh primitives, mm, product frame (base on
z = 0): random blobs, jugs with a handle, cans with a spout, trigger sprayers, figurines,
animals and tool-like L shapes. Every kind draws its sizes from `rng`.
"""
from __future__ import annotations

import numpy as np
import trimesh
from trimesh.transformations import rotation_matrix

KINDS = ("blob", "jug", "spout", "sprayer", "figurine", "animal", "tool")


def _on_plate(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    lo, hi = mesh.bounds
    mesh.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    return mesh


def _cyl(r: float, h: float, at=(0, 0, 0), sections: int = 32) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=r, height=h, sections=sections)
    m.apply_translation([at[0], at[1], at[2] + h / 2])
    return m


def _box(ext, at=(0, 0, 0)) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=ext)
    m.apply_translation([at[0], at[1], at[2] + ext[2] / 2])
    return m


def _capsule(r: float, length: float, a: np.ndarray, b: np.ndarray) -> trimesh.Trimesh:
    """A capsule of radius r from point a to point b."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    L = max(np.linalg.norm(d), 1e-6)
    m = trimesh.creation.capsule(height=L, radius=r, count=[12, 12])
    z = np.array([0, 0, 1.0])
    axis = np.cross(z, d / L)
    ang = np.arccos(np.clip(d @ z / L, -1, 1))
    if np.linalg.norm(axis) > 1e-9:
        m.apply_transform(rotation_matrix(ang, axis))
    elif d[2] < 0:
        m.apply_transform(rotation_matrix(np.pi, [1, 0, 0]))
    m.apply_translation((a + b) / 2)
    return m


def _body(rng: np.random.Generator, r: float, h: float) -> trimesh.Trimesh:
    if rng.random() < 0.5:
        return _cyl(r, h)
    return _box([2 * r * rng.uniform(0.8, 1.4), 2 * r * rng.uniform(0.5, 1.0), h])


def blob(rng: np.random.Generator) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=3)
    V = m.vertices
    disp = np.zeros(len(V))
    for _ in range(int(rng.integers(3, 7))):
        k = rng.normal(size=3)
        k *= rng.uniform(1.0, 3.0) / np.linalg.norm(k)
        disp += rng.uniform(0.15, 0.4) * np.cos(V @ k + rng.uniform(0, 2 * np.pi))
    m.vertices = V * (1 + disp)[:, None]
    m.apply_scale(rng.uniform(25, 90, size=3))
    m.apply_transform(rotation_matrix(rng.uniform(0, np.pi), rng.normal(size=3)))
    return _on_plate(m)


def jug(rng: np.random.Generator) -> trimesh.Trimesh:
    r, h = rng.uniform(25, 60), rng.uniform(80, 240)
    parts = [_body(rng, r, h)]
    R = rng.uniform(0.25, 0.4) * h
    t = rng.uniform(0.12, 0.3) * r
    tor = trimesh.creation.torus(major_radius=R, minor_radius=t, major_sections=32, minor_sections=10)
    tor.apply_transform(rotation_matrix(np.pi / 2, [1, 0, 0]))
    tor.apply_translation([r * rng.uniform(0.6, 0.9), 0, h * rng.uniform(0.45, 0.65)])
    parts.append(tor)
    if rng.random() < 0.5:
        parts.append(_cyl(r * rng.uniform(0.25, 0.45), h * 0.12, at=(-r * 0.3, 0, h)))
    return _on_plate(trimesh.util.concatenate(parts))


def spout(rng: np.random.Generator) -> trimesh.Trimesh:
    r, h = rng.uniform(30, 70), rng.uniform(60, 200)
    parts = [_body(rng, r, h)]
    L = rng.uniform(0.6, 1.3) * r
    z0 = h * rng.uniform(0.2, 0.8)
    ang = np.radians(rng.uniform(20, 60))
    a = np.array([r * 0.7, 0, z0])
    b = a + L * np.array([np.cos(ang), 0, np.sin(ang)])
    parts.append(_capsule(rng.uniform(4, 12), L, a, b))
    if rng.random() < 0.5:
        parts.append(_capsule(rng.uniform(4, 8), h * 0.4, [-r, 0, h * 0.3], [-r * 1.4, 0, h * 0.7]))
    return _on_plate(trimesh.util.concatenate(parts))


def sprayer(rng: np.random.Generator) -> trimesh.Trimesh:
    r, h = rng.uniform(25, 50), rng.uniform(120, 230)
    parts = [_body(rng, r, h)]
    nr, nh = r * rng.uniform(0.35, 0.5), rng.uniform(10, 25)
    parts.append(_cyl(nr, nh, at=(0, 0, h)))
    top = h + nh
    hh = rng.uniform(25, 45)
    hl = nr + r * rng.uniform(0.8, 1.5) + rng.uniform(10, 40)  # the head reaches out past the body
    off = hl / 2 - nr * rng.uniform(1.0, 1.5)
    parts.append(_box([hl, nr * 2 * rng.uniform(0.9, 1.3), hh], at=(off, 0, top)))
    tl = rng.uniform(20, 40)
    trig = _box([6, 10, tl])
    trig.apply_transform(rotation_matrix(np.radians(rng.uniform(10, 35)), [0, 1, 0]))
    trig.apply_translation([off + hl * 0.25, 0, top - tl * 0.6])
    parts.append(trig)
    return _on_plate(trimesh.util.concatenate(parts))


def figurine(rng: np.random.Generator) -> trimesh.Trimesh:
    s = rng.uniform(0.6, 1.6)
    bw, bh = rng.uniform(18, 30) * s, rng.uniform(40, 70) * s
    leg = rng.uniform(25, 50) * s
    parts = []
    for side in (-1, 1):
        a = np.array([side * bw * 0.4, rng.uniform(-5, 5) * s, 0])
        parts.append(_capsule(bw * 0.22, leg, a + [0, 0, 4], a + [rng.uniform(-8, 8) * s, 0, leg]))
    parts.append(_capsule(bw * 0.5, bh, [0, 0, leg], [rng.uniform(-6, 6) * s, rng.uniform(-4, 4) * s, leg + bh]))
    head = trimesh.creation.icosphere(subdivisions=2, radius=bw * rng.uniform(0.45, 0.7))
    head.apply_translation([rng.uniform(-6, 6) * s, rng.uniform(-6, 6) * s, leg + bh + bw * 0.6])
    parts.append(head)
    for side in (-1, 1):  # arms at different angles
        sh = np.array([side * bw * 0.55, 0, leg + bh * 0.85])
        ang = np.radians(rng.uniform(-70, 160))
        L = rng.uniform(25, 45) * s
        end = sh + L * np.array([side * np.sin(ang) * 0.9, rng.uniform(-0.6, 0.6), -np.cos(ang)])
        parts.append(_capsule(bw * 0.16, L, sh, end))
    if rng.random() < 0.5:  # a hat or a held object
        parts.append(_cyl(bw * rng.uniform(0.3, 0.6), bw * rng.uniform(0.4, 1.0),
                          at=(rng.uniform(-8, 8) * s, 0, leg + bh + bw * 1.1), sections=16))
    m = trimesh.util.concatenate(parts)
    m.apply_transform(rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 0, 1]))
    return _on_plate(m)


def animal(rng: np.random.Generator) -> trimesh.Trimesh:
    s = rng.uniform(0.6, 1.6)
    L, r = rng.uniform(60, 110) * s, rng.uniform(14, 24) * s
    leg = rng.uniform(20, 45) * s
    parts = [_capsule(r, L, [-L / 2, 0, leg + r], [L / 2, 0, leg + r * rng.uniform(1.0, 1.5)])]
    for x in (-L * 0.4, L * 0.4):
        for y in (-r * 0.6, r * 0.6):
            parts.append(_capsule(r * 0.3, leg, [x, y, r * 0.3], [x + rng.uniform(-5, 5), y, leg + r]))
    head = trimesh.creation.icosphere(subdivisions=2, radius=r * rng.uniform(0.8, 1.2))
    head.apply_translation([L / 2 + r * 0.8, 0, leg + r * rng.uniform(1.8, 2.8)])
    parts.append(head)
    parts.append(_capsule(r * 0.2, r * 2, [-L / 2 - r * 0.5, 0, leg + r * 1.3],
                          [-L / 2 - r * 1.8, rng.uniform(-5, 5), leg + r * rng.uniform(1.5, 3.5)]))
    m = trimesh.util.concatenate(parts)
    m.apply_transform(rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 0, 1]))
    return _on_plate(m)


def tool(rng: np.random.Generator) -> trimesh.Trimesh:
    gh, gw = rng.uniform(80, 160), rng.uniform(25, 40)
    parts = [_box([gw * 1.6, gw * 1.5, gw * 0.9])]  # base / battery
    grip = _box([gw, gw * 0.8, gh])
    grip.apply_transform(rotation_matrix(np.radians(rng.uniform(-20, 5)), [0, 1, 0]))
    grip.apply_translation([0, 0, gw * 0.6])
    parts.append(grip)
    bl = rng.uniform(90, 200)
    barrel = _capsule(rng.uniform(18, 30), bl, [-gw * 0.6, 0, gh + gw * 0.3], [bl - gw * 0.6, 0, gh + gw * 0.3])
    parts.append(barrel)
    if rng.random() < 0.7:
        parts.append(_capsule(rng.uniform(4, 9), 30, [bl - gw * 0.6, 0, gh + gw * 0.3],
                              [bl - gw * 0.6 + rng.uniform(20, 50), 0, gh + gw * 0.3]))
    m = trimesh.util.concatenate(parts)
    if rng.random() < 0.5:
        m.apply_transform(rotation_matrix(np.pi, [0, 0, 1]))
    return _on_plate(m)


BUILDERS = {"blob": blob, "jug": jug, "spout": spout, "sprayer": sprayer, "figurine": figurine,
            "animal": animal, "tool": tool}


def negative(rng: np.random.Generator, kind: str | None = None) -> tuple[str, trimesh.Trimesh]:
    """(kind, mesh) of one random not-catalogable product."""
    if kind is None:
        kind = KINDS[int(rng.integers(len(KINDS)))]
    if kind not in BUILDERS:
        raise KeyError(f"unknown negative shape kind '{kind}', expected one of {', '.join(KINDS)}")
    return kind, BUILDERS[kind](rng)
