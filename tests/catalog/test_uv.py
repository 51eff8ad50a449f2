"""UV layouts of the catalog's quad meshes: islands, seams, texel density, stability, OBJ/trimesh
output and detail levels."""
from __future__ import annotations

import zlib

import numpy as np
import pytest
import shapely
from scipy.spatial import cKDTree
import trimesh

import catalog
from catalog import uv
from catalog.errors import BuildError
from catalog.mesh import QuadMesh, UVLayout
from catalog.shape import rings_to_mesh

GUTTER = uv.GUTTER_PX / uv.ATLAS_PX
ROTATIONAL = [a.code for a in catalog.archetypes() if a.can_rotate]


def _overlap(mesh) -> float:
    """Area of the UV plane that two faces cover, over the UV area of all faces (shared edges
    cover none)."""
    polys = shapely.polygons(mesh.uvs[mesh.uv_triangles()])
    total = float(shapely.area(polys).sum())
    return (total - shapely.union_all(polys).area) / total


def _signed_uv_areas(mesh) -> np.ndarray:
    q = mesh.uvs[mesh.uv_triangles()]
    d1, d2 = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
    return 0.5 * (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])


def _check_layout(mesh, label):
    """Every face mapped, in [0, 1], inside its island, islands apart by the gutter, no two
    faces over one another, none mirrored."""
    assert mesh.has_uvs, label
    assert len(mesh.face_uvs) == len(mesh.faces), label
    assert all(len(f) == len(t) for f, t in zip(mesh.faces, mesh.face_uvs)), label
    covered = sorted(f for isl in mesh.islands for f in isl["faces"])
    assert covered == list(range(len(mesh.faces))), label  # each face in exactly one island
    rects = np.array([isl["rect"] for isl in mesh.islands])
    assert np.all(rects[:, :2] >= GUTTER - 1e-12) and np.all(rects[:, 2:] <= 1 - GUTTER + 1e-12), label
    for a in range(len(rects)):
        for b in range(a + 1, len(rects)):
            gap_u = max(rects[b, 0] - rects[a, 2], rects[a, 0] - rects[b, 2])
            gap_v = max(rects[b, 1] - rects[a, 3], rects[a, 1] - rects[b, 3])
            assert max(gap_u, gap_v) >= 2 * GUTTER - 1e-12, (label, mesh.islands[a]["name"], mesh.islands[b]["name"])
    for isl in mesh.islands:
        u0, v0, u1, v1 = isl["rect"]
        pts = mesh.uvs[[i for f in isl["faces"] for i in mesh.face_uvs[f]]]
        assert np.all(pts >= [u0 - 1e-12, v0 - 1e-12]) and np.all(pts <= [u1 + 1e-12, v1 + 1e-12]), (label, isl["name"])
    assert _overlap(mesh) < 1e-9, label
    mm, area = uv.texel_density(mesh)
    ok = area > 1e-6 * area.max()
    tri_ok = np.repeat(ok, [1 if len(f) == 3 else 2 for f in mesh.faces])
    assert np.all(_signed_uv_areas(mesh)[tri_ok] > 0), label  # same orientation as the faces: not mirrored


def _check_seam_at_back(model, label):
    """The side island's u = 0 edge runs through the ring samples nearest +Y (the back)."""
    mesh, rings = model.quad_mesh, model.shape.rings()
    n = len(rings[0])
    side = next(isl for isl in mesh.islands if isl["name"] == "side")
    u0 = side["rect"][0]
    seam = {v for f in side["faces"] for v, t in zip(mesh.faces[f], mesh.face_uvs[f]) if abs(mesh.uvs[t, 0] - u0) < 1e-12}
    assert len(seam) >= 2, label
    for v in seam:
        ring = rings[v // n]
        p = ring[v % n]
        assert p[1] > 0 and p[1] >= ring[:, 1].max() - 1e-9, (label, p)
        assert abs(np.arctan2(p[1], p[0]) - np.pi / 2) <= np.abs(np.arctan2(ring[:, 1], ring[:, 0]) - np.pi / 2).min() + 1e-9


@pytest.mark.parametrize("code", catalog.codes())
def test_default_layout_of_every_archetype(code):
    model = catalog.build(code)
    mesh = model.quad_mesh
    _check_layout(mesh, code)
    assert uv.density_spread(mesh) < 2.0, (code, uv.density_spread(mesh))
    names = {isl["name"] for isl in mesh.islands}
    if code.startswith("0201") and code.endswith("04"):
        assert names == {"side", "front", "back"}
    else:
        assert {"side", "top", "bottom"} <= names, names
        _check_seam_at_back(model, code)
    assert mesh.seams and all(a != b for a, b in mesh.seams)


@pytest.mark.parametrize("code", ROTATIONAL)
def test_rotational_models_get_layouts(code):
    model = catalog.build(code, rotational=True)
    mesh = model.quad_mesh
    _check_layout(mesh, code)
    _check_seam_at_back(model, code)
    assert uv.density_spread(mesh) < 2.0


def test_measured_revolve_gets_a_layout():
    model = catalog.revolve([[10, 0], [20, 5], [22, 40], [20, 80], [9, 95], [9, 110]])
    _check_layout(model.quad_mesh, "revolve")
    _check_seam_at_back(model, "revolve")


@pytest.mark.parametrize("code", catalog.codes())
def test_random_parameter_sets_get_valid_layouts(code):
    arch = catalog.get(code)
    rng = np.random.default_rng(zlib.crc32(code.encode()) + 7)
    for _ in range(2):
        _check_layout(arch.build(arch.sample(rng)).quad_mesh, code)


def test_geometry_and_exports_stay_as_they_were(tmp_path):
    for code in ("010101", "020104", "030102", "050203"):
        model = catalog.build(code)
        mesh = model.quad_mesh
        plain = rings_to_mesh(model.shape.rings()) if hasattr(model.shape, "rings") else model.shape.quad_mesh()
        assert np.array_equal(mesh.vertices, plain.vertices) and mesh.faces == plain.faces
        paths = model.export(tmp_path / code, ("obj",))
        text = paths["obj"].read_text()
        assert "vt " not in text and "mtllib" not in text
        mesh.untextured().write_obj(tmp_path / "plain.obj", header=f"capture-station archetype {code}\nunits: mm, Z up, product frame")
        assert (tmp_path / "plain.obj").read_bytes() == paths["obj"].read_bytes()


def test_untextured_obj_format_is_unchanged(tmp_path):
    mesh = QuadMesh(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.5]]), [[0, 1, 2, 3], [0, 2, 1]])
    mesh.write_obj(tmp_path / "m.obj", header="a\nb")
    assert (tmp_path / "m.obj").read_text() == (
        "# a\n# b\nv 0.00000 0.00000 0.00000\nv 1.00000 0.00000 0.00000\nv 1.00000 1.00000 0.00000\n"
        "v 0.00000 1.00000 0.50000\nf 1 2 3 4\nf 1 3 2\n")


@pytest.mark.parametrize("code", ["020102", "020104", "040302"])
def test_obj_round_trip_keeps_uvs(tmp_path, code):
    mesh = catalog.build(code).quad_mesh
    mesh.write_obj(tmp_path / "m.obj", header="textured", mtl="m.mtl")
    text = (tmp_path / "m.obj").read_text().splitlines()
    assert "mtllib m.mtl" in text and "usemtl label" in text
    assert sum(line.startswith("vt ") for line in text) == len(mesh.uvs)
    assert sum(len(line.split()) == 5 for line in text if line.startswith("f ")) == mesh.n_quads  # quads stay quads
    loaded = trimesh.load(tmp_path / "m.obj", process=False, force="mesh")
    assert loaded.visual.uv is not None and len(loaded.visual.uv) == len(loaded.vertices)
    # every (position, UV) pair read back is one of ours, to the file's precision, and all of ours come back
    pairs = {(v, t) for f, ft in zip(mesh.faces, mesh.face_uvs) for v, t in zip(f, ft)}
    ours = np.array([np.r_[mesh.vertices[v] / 1e-5, mesh.uvs[t] / 1e-6] for v, t in pairs])
    theirs = np.column_stack([loaded.vertices / 1e-5, loaded.visual.uv / 1e-6])
    d, nearest = cKDTree(ours).query(theirs, p=np.inf)
    assert np.all(d <= 1.0) and len(set(nearest)) == len(ours) == len(theirs)
    assert abs(loaded.area - mesh.to_trimesh().area) < 1e-6 * loaded.area


def test_trimesh_with_uvs():
    model = catalog.build("050102")
    mesh = model.quad_mesh
    tm = mesh.to_trimesh_uv({"archetype": "050102"})
    assert isinstance(tm.visual, trimesh.visual.TextureVisuals)
    assert tm.visual.uv.shape == (len(tm.vertices), 2) and len(tm.vertices) == len(mesh.uvs)
    assert len(tm.faces) == len(mesh.triangles())
    fq = tm.metadata["face_quad"]
    assert len(fq) == len(tm.faces) and fq[0] == 0 and fq[-1] == len(mesh.faces) - 1
    assert np.allclose(tm.vertices[tm.faces], mesh.vertices[mesh.triangles()])
    assert np.allclose(tm.visual.uv[tm.faces], mesh.uvs[mesh.uv_triangles()])
    assert abs(tm.area - model.mesh.area) < 1e-9 * tm.area
    assert len(tm.vertices) > len(model.mesh.vertices)  # split at the seams
    assert tm.metadata["archetype"] == "050102"


def _ring_fractions(ring: np.ndarray) -> np.ndarray:
    """Each sample's share of the ring's perimeter counter-clockwise from the sample nearest +Y."""
    s = int(np.argmin(np.round(np.abs(np.arctan2(ring[:, 1], ring[:, 0]) - np.pi / 2), 9)))
    r = np.roll(ring[:, :2], -s, axis=0)
    seg = np.linalg.norm(np.diff(np.vstack([r, r[:1]]), axis=0), axis=1)
    return np.roll(np.r_[0.0, np.cumsum(seg)[:-1]] / seg.sum(), s)


def _side_uvs_of_ring(mesh, first_vertex: int, n: int) -> dict[int, np.ndarray]:
    side = next(isl for isl in mesh.islands if isl["name"] == "side")
    out = {}
    for f in side["faces"]:
        for v, t in zip(mesh.faces[f], mesh.face_uvs[f]):
            if first_vertex <= v < first_vertex + n and (v not in out or mesh.uvs[t, 0] < out[v][0]):
                out[v - first_vertex] = mesh.uvs[t]  # the seam's u = 0 copy
    return out


@pytest.mark.parametrize("code, change", [("040101", {"height": 240.0, "width_0": 90.0, "depth_0": 60.0}),
                                          ("050101", {"height": 150.0, "z_1": 50.0, "width_1": 80.0})])
def test_same_label_point_same_uv_after_re_modelling(code, change):
    """With the layout made from the first parameters, a point at the same fraction around and
    up lands on the same UV after re-modelling."""
    arch = catalog.get(code)
    for rotational in (False, True):
        first = arch.resolve({}, rotational)
        models = [catalog.build(code, arch.resolve(p, rotational), rotational=rotational) for p in ({}, change)]
        meshes = [m.quad_mesh_at(0, uv_reference=first) for m in models]
        assert [i["rect"] for i in meshes[0].islands] == [i["rect"] for i in meshes[1].islands]
        at_fractions = []
        for model, mesh in zip(models, meshes):
            side = next(isl for isl in mesh.islands if isl["name"] == "side")
            rings = model.shape.rings()
            n = len(rings[0])
            bottom = _side_uvs_of_ring(mesh, 0, n)  # the base ring: fraction up 0
            frac = _ring_fractions(rings[0])
            assert len(bottom) == n
            for i, q in bottom.items():
                assert np.allclose(q, uv.label_uv(side, frac[i], 0.0), atol=1e-9, rtol=0), (code, i)
            at_fractions.append([uv.label_uv(side, f, 0.0) for f in (0.0, 0.25, 0.5)])
            if rotational:  # circles: -X a quarter of the way round from +Y, -Y half way
                assert np.allclose(bottom[n // 2], uv.label_uv(side, 0.25, 0.0), atol=1e-9, rtol=0)
                assert np.allclose(bottom[3 * n // 4], uv.label_uv(side, 0.5, 0.0), atol=1e-9, rtol=0)
        assert np.allclose(at_fractions[0], at_fractions[1], atol=1e-9, rtol=0)
        # without a reference each model's rectangles fit its own proportions
        own = [m.quad_mesh for m in models]
        assert [i["rect"] for i in own[0].islands] == [i["rect"] for i in meshes[0].islands]
        assert [i["rect"] for i in own[1].islands] != [i["rect"] for i in meshes[1].islands]


def test_layout_fixed_at_the_archetype_defaults():
    for code in ("020101", "020104", "030101", "040302"):
        arch = catalog.get(code)
        ref = [i["rect"] for i in catalog.build(code).quad_mesh.islands]
        model = arch.build(arch.sample(np.random.default_rng(3)))
        mesh = model.quad_mesh_at(0, uv_reference="defaults")
        assert [i["rect"] for i in mesh.islands] == ref
        _check_layout(mesh, code)
        assert [i["rect"] for i in model.quad_mesh_at(1, uv_reference="defaults").islands] == ref
    with pytest.raises(BuildError, match="a UV reference is 'defaults' or a parameter set"):
        catalog.build("020101").quad_mesh_at(0, uv_reference="default")
    with pytest.raises(catalog.ParameterError):
        catalog.build("020101").quad_mesh_at(0, uv_reference={"width": 1.0})


@pytest.mark.parametrize("code, rotational", [("010101", False), ("020103", False), ("020104", False), ("020201", False),
                                              ("030102", False), ("040203", False), ("050302", False), ("050204", True)])
def test_detail_levels_share_the_layout(code, rotational):
    model = catalog.build(code, rotational=rotational)
    full = model.quad_mesh
    assert model.quad_mesh_at(0) is full
    rects = {i["name"]: i["rect"] for i in full.islands}
    n_faces = len(full.faces)
    for level in (1, 2):
        lod = model.quad_mesh_at(level)
        _check_layout(lod, f"{code} level {level}")
        assert {i["name"]: i["rect"] for i in lod.islands} == rects
        assert len(lod.faces) < n_faces or code == "020103"  # sharp rectangles have nothing to drop
        n_faces = len(lod.faces)
        assert np.allclose(lod.to_trimesh().extents, model.mesh.extents, atol=0.02 * model.mesh.extents.max())
        # a point of both meshes (in the same island) has the same UV in both (one of the two at a seam)
        full_uv: dict = {}
        for isl in full.islands:
            for f in isl["faces"]:
                for v, t in zip(full.faces[f], full.face_uvs[f]):
                    full_uv.setdefault((tuple(np.round(full.vertices[v], 6)), isl["name"]), []).append(full.uvs[t])
        shared = 0
        for isl in lod.islands:
            for f in isl["faces"]:
                for v, t in zip(lod.faces[f], lod.face_uvs[f]):
                    key = (tuple(np.round(lod.vertices[v], 6)), isl["name"])
                    if key in full_uv:
                        assert np.abs(np.array(full_uv[key]) - lod.uvs[t]).max(axis=1).min() < 1e-9, (code, level, key)
                        shared += 1
        assert shared > 0


def test_bad_uvs_and_levels_are_named():
    mesh = QuadMesh(np.zeros((4, 3)), [[0, 1, 2, 3]])
    with pytest.raises(BuildError, match="face 0 has 4 vertices but 3 UV indices"):
        mesh.set_uvs(UVLayout(np.zeros((4, 2)), [[0, 1, 2]], []))
    with pytest.raises(BuildError, match=r"must lie in \[0, 1\]"):
        mesh.set_uvs(UVLayout(np.full((4, 2), 1.5), [[0, 1, 2, 3]], []))
    with pytest.raises(BuildError, match="this mesh has no UV layout"):
        mesh.to_trimesh_uv()
    with pytest.raises(BuildError, match="detail level must be an integer 0..2"):
        catalog.build("040101").quad_mesh_at(3)


def test_pack_keeps_one_density_and_the_gutter():
    sizes = [(360.0, 180.0), (120.0, 60.0), (120.0, 60.0), (10.0, 300.0)]
    rects = np.array(uv.pack(sizes))
    scale = (rects[:, 2] - rects[:, 0]) / [w for w, _ in sizes]
    assert np.allclose(scale, scale[0]) and np.allclose((rects[:, 3] - rects[:, 1]) / [h for _, h in sizes], scale[0])
    assert rects.min() >= GUTTER - 1e-12 and rects.max() <= 1 - GUTTER + 1e-12
    boxes = shapely.box(rects[:, 0] - GUTTER, rects[:, 1] - GUTTER, rects[:, 2] + GUTTER, rects[:, 3] + GUTTER)
    assert abs(shapely.union_all(boxes).area - shapely.area(boxes).sum()) < 1e-12
    assert scale[0] * 360 > 0.9  # the widest island takes most of the width
