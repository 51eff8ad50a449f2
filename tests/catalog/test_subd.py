"""Catmull-Clark with creases (catalog.subd_eval) and the catalog's subdivision cages
(catalog.subd), measured against the CAD surface (catalog.subd_check)."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

import catalog
from catalog.errors import SubdError
from catalog.subd import subd_cage
from catalog.subd_eval import INFINITE_SHARPNESS, Topology, limit_matrix, limit_surface, subdivide
from catalog.subd_structure import graded_fractions


def cube(half: float = 1.0):
    """The cube [-half, half]^3: 8 vertices, 6 outward quads."""
    v = np.array(list(itertools.product([-1, 1], repeat=3)), dtype=float) * half
    idx = {tuple(p): i for i, p in enumerate(np.sign(v).astype(int))}

    def q(*ps):
        return [idx[p] for p in ps]

    faces = [q((-1, -1, -1), (-1, 1, -1), (1, 1, -1), (1, -1, -1)), q((-1, -1, 1), (1, -1, 1), (1, 1, 1), (-1, 1, 1)),
             q((-1, -1, -1), (1, -1, -1), (1, -1, 1), (-1, -1, 1)), q((1, 1, -1), (-1, 1, -1), (-1, 1, 1), (1, 1, 1)),
             q((-1, -1, -1), (-1, -1, 1), (-1, 1, 1), (-1, 1, -1)), q((1, -1, -1), (1, 1, -1), (1, 1, 1), (1, -1, 1))]
    return v, faces


def test_fully_creased_cube_stays_the_cube():
    v, faces = cube()
    plain = Topology.from_faces(faces, 8)
    top = Topology.from_faces(faces, 8, creases=plain.edges)
    assert np.all(top.vertex_kind == 3)  # three creases at every vertex: corners
    for levels in (1, 3):
        pts, sub = subdivide(v, top, levels)
        lim, _ = limit_surface(v, top, levels)
        for p in (pts, lim):
            # every point on the cube's surface, the cube's corners where they were
            assert np.allclose(np.abs(p).max(axis=1), 1.0, atol=1e-12)
            assert np.allclose(p[:8], v)
        assert len(pts) == {1: 26, 3: 386}[levels]
    # the faces stay flat and fill the cube's faces: a dense sample reaches each face's centre
    lim, _ = limit_surface(v, top, 3)
    for axis, sign in itertools.product(range(3), (-1, 1)):
        centre = np.zeros(3)
        centre[axis] = sign
        assert np.min(np.linalg.norm(lim - centre, axis=1)) < 1e-12


def test_uncreased_cube_limit_is_the_known_one():
    v, faces = cube()
    top = Topology.from_faces(faces, 8)
    # corners: (n^2 v + 4 sum e + sum d) / (n (n + 5)) with n = 3: (9 + 4 - 1) / 24 of the half side
    lim0, _ = limit_surface(v, top, 0)
    assert np.allclose(lim0, v * 0.5)
    # face centres (face points after one step): (16 + 16 * 3/4 + 4 * 5/9) / 36 = 68/81 of the half side
    lim1, sub = limit_surface(v, top, 1)
    face_pts = lim1[8 + 12:]
    assert np.allclose(np.abs(face_pts).max(axis=1), 68 / 81, atol=1e-12)
    # the stencil is the limit of subdivision: seven steps come within 1e-4 of it
    pts7, _ = subdivide(v, top, 7)
    assert abs(np.abs(pts7).max() - 68 / 81) < 1e-4
    assert np.allclose(pts7[:8], v * 0.5, atol=1e-4)


def test_regular_grid_limit_is_the_bicubic_b_spline():
    """On a torus of quads (every vertex of valence 4) the limit of a vertex is the uniform
    bicubic B-spline's: (1, 4, 1) x (1, 4, 1) / 36 of its 3 x 3 neighbourhood."""
    nu, nv = 8, 6
    rng = np.random.default_rng(1)
    grid = rng.normal(size=(nu, nv, 3))
    ids = np.arange(nu * nv).reshape(nu, nv)
    faces = [[ids[i, j], ids[(i + 1) % nu, j], ids[(i + 1) % nu, (j + 1) % nv], ids[i, (j + 1) % nv]]
             for i in range(nu) for j in range(nv)]
    top = Topology.from_faces(faces, nu * nv)
    lim, _ = limit_surface(grid.reshape(-1, 3), top, 0)
    w = np.array([1.0, 4.0, 1.0]) / 6
    expect = sum(w[a] * w[b] * np.roll(np.roll(grid, 1 - a, axis=0), 1 - b, axis=1)
                 for a in range(3) for b in range(3))
    assert np.allclose(lim, expect.reshape(-1, 3), atol=1e-12)


def test_creased_rim_is_the_cubic_b_spline_and_its_face_stays_flat():
    v, faces = cube()
    top_face = faces[1]
    rim = [(top_face[i], top_face[(i + 1) % 4]) for i in range(4)]
    top = Topology.from_faces(faces, 8, creases=rim)
    lim, _ = limit_surface(v, top, 3)
    up = v[:, 2] > 0
    # a rim vertex follows the B-spline curve rule: (1, 4, 1) / 6 of the rim's square
    assert np.allclose(lim[:8][up], v[up] * [4 / 6, 4 / 6, 1.0])
    # the top face stays in its plane; everything else lies below it
    assert np.isclose(lim[:, 2].max(), 1.0)
    # mid-span, the uniform cubic B-spline of the square: (-1 + 23 + 23 - 1) / 48 of the half side
    assert np.isclose(lim[np.isclose(lim[:, 2], 1.0)][:, :2].max(), 44 / 48)
    assert lim[:, 2].min() > -1.0


def test_triangles_refine_into_quads_and_limits_need_a_step():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    faces = [[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]]
    top = Topology.from_faces(faces, 4)
    with pytest.raises(SubdError, match="at least one subdivision step"):
        limit_surface(v, top, 0)
    lim, sub = limit_surface(v, top, 2)
    assert sub.all_quads and len(sub.face_sizes) == 4 * 3 * 4
    # the limit is a smooth closed surface inside the tetrahedron's hull
    assert lim.min() > 0 and lim.sum(axis=1).max() < 1
    _, L = limit_matrix(top, 1)
    assert np.allclose(L.sum(axis=1), 1.0)  # affine: every limit point a weighted average


@pytest.mark.parametrize("faces, creases, message", [
    ([[0, 1]], (), "at least 3"),
    ([[0, 1, 9]], (), r"\[0, 4\)"),
    ([[0, 1, 1]], (), "repeats a vertex"),
    ([[0, 1, 2], [0, 1, 3]], (), "runs the same way"),
    ([[0, 1, 2], [1, 0, 3], [0, 1, 3][::-1]], (), "same way"),
    ([[0, 1, 2]], [(0, 3)], "crease \\(0, 3\\) is not an edge"),
])
def test_bad_cages_are_named(faces, creases, message):
    with pytest.raises(SubdError, match=message):
        Topology.from_faces(faces, 4, creases)


def test_graded_fractions_grow_by_the_ratio():
    t = graded_fractions(52.0, 1.25, 52.0)
    x = np.r_[0.0, t, 1.0] * 52.0
    gaps = np.diff(x)
    assert np.all(np.diff(x) > 0)
    assert np.allclose(gaps[:4], [2.5, 5.0, 10.0, 20.0])
    assert gaps[-2] / 2 <= gaps[-1] <= 3 * gaps[-2]
    assert len(graded_fractions(5.0, 4.0, 5.0)) == 0


def test_sharp_box_cage_is_the_box():
    model = catalog.build("020101")
    cage = subd_cage(model)
    assert len(cage.vertices) == 8 and len(cage.faces) == 6
    assert len(cage.creases) == 12 and sorted(cage.corners) == list(range(8))
    assert np.all(cage.crease_sharpness == INFINITE_SHARPNESS)
    pts, quads = cage.limit_surface(3)
    w, d, h = model.overall
    assert np.allclose(pts.min(axis=0), [-w / 2, -d / 2, 0]) and np.allclose(pts.max(axis=0), [w / 2, d / 2, h])
    on_face = np.isclose(np.abs(pts[:, 0]), w / 2) | np.isclose(np.abs(pts[:, 1]), d / 2) | np.isclose(pts[:, 2], 0) \
        | np.isclose(pts[:, 2], h)
    assert on_face.all()


def test_interpolating_cage_passes_through_the_quad_mesh():
    model = catalog.build("050102")
    cage = subd_cage(model)
    qm = model.quad_mesh
    assert [list(f) for f in cage.faces] == [list(f) for f in qm.faces]
    _, L = limit_matrix(cage.topology, 1)
    assert np.abs(L[: len(qm.vertices)] @ cage.vertices - qm.vertices).max() < 1e-8
    # the rims of the caps and the step under the cap are creases; the smooth body is not
    zs = qm.vertices[cage.creases].reshape(-1, 3)[:, 2]
    stations = np.unique(np.round(zs, 6))
    p = model.params
    assert 0.0 in stations and p["height"] in stations
    assert np.isclose(stations, p["height"] - p["cap_height"]).any()  # cap over neck
    assert not np.isclose(stations, 35.0).any()  # inside the body's first smooth interval


def test_rounded_box_cage_grades_its_straight_sides():
    model = catalog.build("020102")
    cage = subd_cage(model)
    ring = len(cage.vertices) // 2 - 1  # two rings and the caps' centres
    assert ring > 48  # columns added where the long sides meet the corners
    assert len(cage.corners) == 0  # rounded edges: the rims are creases, nothing meets three


def test_write_obj_keeps_quads_and_writes_creases_as_comments(tmp_path):
    cage = subd_cage(catalog.build("020104"))
    path = cage.write_obj(tmp_path / "cage.obj", header="archetype 020104\nunits: mm")
    lines = path.read_text().splitlines()
    verts = [ln for ln in lines if ln.startswith("v ")]
    faces = [ln.split()[1:] for ln in lines if ln.startswith("f ")]
    creases = [ln.split()[2:] for ln in lines if ln.startswith("# crease ")]
    corners = [ln.split()[2:] for ln in lines if ln.startswith("# corner ")]
    assert len(verts) == len(cage.vertices) and len(faces) == len(cage.faces)
    assert [len(f) for f in faces] == [len(f) for f in cage.faces] and max(len(f) for f in faces) == 4
    assert len(creases) == len(cage.creases) and all(c[2] == "10" for c in creases)
    assert len(corners) == len(cage.corners) == 8
    a, b = (int(x) - 1 for x in creases[0][:2])
    assert {a, b} == set(cage.creases[0].tolist())
    read = np.array([[float(x) for x in ln.split()[1:]] for ln in verts])
    assert np.allclose(read, cage.vertices, atol=1e-6)
    idx, lengths, sharp = cage.usd_creases()
    assert len(idx) == 2 * len(cage.creases) and set(lengths) == {2} and set(sharp) == {10.0}


# One archetype per macro family; the CAD surface sampled 2 mm apart to stay fast (coarser than
# the 0.5 mm of the figures in docs/subd.md, which cover every archetype).
FAMILY_REPRESENTATIVES = ["010102", "020201", "030102", "040303", "050101"]


@pytest.mark.parametrize("code", FAMILY_REPRESENTATIVES)
def test_fitted_cage_limit_lies_within_0_2_mm_of_the_cad_surface(code):
    from catalog.subd_check import CadReference, cage_deviation

    model = catalog.build(code)
    ref = CadReference(model, tolerance=0.05, step=2.0)
    plain = cage_deviation(subd_cage(model), ref, levels=3, back_samples=5000)
    fitted = cage_deviation(subd_cage(model, reference=ref.nearest), ref, levels=3, back_samples=5000)
    assert plain.max_mm < 0.2 and plain.back_max_mm < 0.2
    assert fitted.max_mm < 0.2 and fitted.back_max_mm < 0.2
    assert fitted.p95_mm <= plain.p95_mm + 1e-9  # the fit to the CAD surface only brings it closer
