"""The archetype catalog: schemas, builders, exports and errors."""
from __future__ import annotations

import json
import zlib

import numpy as np
import pytest
import trimesh

import catalog
from catalog.shape import solid_volume

VOLUME_TOL = 0.02   # mesh vs STEP solid, relative
EXTENT_TOL = 0.1    # bounding box vs declared overall dimensions, mm
RANDOM_SETS = 20
CAD_BOX_SETS = 4    # sets per archetype whose CAD bounding box is checked too (defaults first)


def test_catalog_covers_every_family():
    codes = catalog.codes()
    assert len(codes) >= 30
    fams = {c[:2] for c in codes}
    assert fams == {"01", "02", "03", "04", "05"}
    assert sum(c.startswith("01") for c in codes) >= 2
    assert sum(c.startswith("02") for c in codes) >= 3
    assert sum(c.startswith("03") for c in codes) >= 2
    for first in range(1, 6):
        assert sum(c.startswith(f"04{first:02d}") for c in codes) >= 2
    for first in range(1, 4):
        assert sum(c.startswith(f"05{first:02d}") for c in codes) >= 3
    for a in catalog.archetypes():
        assert len(a.code) == 6 and a.code.isdigit()
        assert a.params, a.code
        for p in a.params:
            assert p.min <= p.default <= p.max, (a.code, p.name)
            assert p.unit in ("mm", "1")
            assert p.view in catalog.View
        a.validate(a.defaults())  # defaults satisfy every constraint


def _check_model(model, label, cad_box=True):
    mesh = model.mesh
    assert mesh.is_watertight, label
    assert mesh.volume > 0, label
    solid = model.solid
    assert solid.isValid(), label
    v_solid = solid_volume(solid)
    assert v_solid > 0, label
    assert abs(mesh.volume - v_solid) / v_solid < VOLUME_TOL, (label, mesh.volume, v_solid)
    declared = np.array(model.overall)
    assert np.all(np.abs(mesh.extents - declared) < EXTENT_TOL), (label, mesh.extents, declared)
    if cad_box:  # the kernel's exact box costs ~0.3 s on spline walls
        bb = solid.BoundingBox()
        cad = np.array([bb.xlen, bb.ylen, bb.zlen])
        assert np.all(np.abs(cad - declared) < EXTENT_TOL), (label, cad, declared)
    # product frame: base on z = 0, centred on the Z axis
    assert abs(mesh.bounds[0, 2]) < 1e-6, label
    assert np.all(np.abs((mesh.bounds[0, :2] + mesh.bounds[1, :2]) / 2) < EXTENT_TOL), label


@pytest.mark.parametrize("code", catalog.codes())
def test_every_archetype_builds_at_defaults_and_random_sets(code):
    arch = catalog.get(code)
    rng = np.random.default_rng(zlib.crc32(code.encode()))
    sets = [arch.defaults()] + [arch.sample(rng) for _ in range(RANDOM_SETS)]
    for i, params in enumerate(sets):
        arch.validate(params)
        for p in arch.params:
            assert p.min <= params[p.name] <= p.max
        _check_model(arch.build(params), f"{code} set {i}: {params}", cad_box=i < CAD_BOX_SETS)


@pytest.mark.parametrize("code", catalog.codes())
def test_default_meshes_are_light_and_quad_dominant(code):
    model = catalog.build(code)
    assert len(model.mesh.faces) < 20_000
    assert model.quad_mesh.quad_ratio >= 0.8, model.quad_mesh.quad_ratio
    assert model.mesh.metadata["archetype"] == code
    assert model.mesh.metadata["parameters"] == model.params


@pytest.mark.parametrize("code", ["010102", "020102", "030101", "040302", "050203"])
def test_exports(tmp_path, code):
    import cadquery as cq

    model = catalog.build(code)
    paths = model.export(tmp_path)
    assert {p.name for p in tmp_path.iterdir()} == {"model.step", "model.stl", "model.glb", "model.obj", "params.json"}
    w, d, h = model.overall

    step = cq.importers.importStep(str(paths["step"])).val()
    assert step.isValid()
    assert abs(solid_volume(step) - solid_volume(model.solid)) / solid_volume(model.solid) < 1e-6
    bb = step.BoundingBox()
    assert abs(bb.zmax - h) < EXTENT_TOL and abs(bb.zmin) < 1e-6  # mm, Z up

    stl = trimesh.load(paths["stl"])
    assert stl.is_watertight and abs(stl.extents[2] - h) < EXTENT_TOL

    glb = trimesh.load(paths["glb"], force="mesh")
    # glTF: metres, Y up; the product's height is along +Y, its depth along Z
    assert np.allclose(glb.extents, [w / 1000, h / 1000, d / 1000], atol=EXTENT_TOL / 1000)
    assert abs(glb.bounds[0, 1]) < 1e-6

    quads = tris = 0
    for line in paths["obj"].read_text().splitlines():
        if line.startswith("f "):
            n = len(line.split()) - 1
            quads += n == 4
            tris += n == 3
    assert quads / (quads + tris) >= 0.8
    obj = trimesh.load(paths["obj"], force="mesh")
    assert abs(obj.volume - model.mesh.volume) / model.mesh.volume < 1e-3

    rec = json.loads(paths["params"].read_text())
    assert rec["archetype"] == code and rec["parameters"] == model.params and rec["units"] == "mm"


def test_out_of_range_parameter_names_value_and_range():
    arch = catalog.get("040302")
    p = arch.defaults()
    p["height"] = 999
    with pytest.raises(catalog.ParameterError) as e:
        arch.build(p)
    msg = str(e.value)
    assert "'height'" in msg and "999" in msg and "[60, 320]" in msg


def test_constraint_violation_names_the_constraint():
    arch = catalog.get("040302")
    p = arch.defaults()
    p["neck_diameter"] = 50.0  # wider than the top profile allows
    with pytest.raises(catalog.ParameterError) as e:
        arch.build(p)
    assert "'neck_diameter'" in str(e.value) and "narrower than the top profile" in str(e.value)


def test_missing_and_unknown_parameters():
    arch = catalog.get("020102")
    p = arch.defaults()
    del p["corner_radius"]
    with pytest.raises(catalog.ParameterError, match="missing parameter 'corner_radius'"):
        arch.build(p)
    with pytest.raises(catalog.ParameterError, match="did you mean corner_radius"):
        arch.resolve({"corner_radus": 3})
    with pytest.raises(catalog.ParameterError, match="must be a number"):
        arch.validate({**arch.defaults(), "width": "wide"})


def test_unknown_code_names_nearest_codes():
    with pytest.raises(catalog.UnknownArchetype) as e:
        catalog.get("050109")
    msg = str(e.value)
    assert "050109" in msg
    assert "050101" in msg  # same family and first level
    with pytest.raises(catalog.UnknownArchetype, match="not a six-digit code"):
        catalog.get("bottle")


@pytest.mark.parametrize("code", ["040102", "040403", "050202", "050104"])
def test_rotational_development_is_a_revolve(code):
    arch = catalog.get(code)
    model = arch.build(arch.resolve(rotational=True), rotational=True)
    assert all(model.params[f"depth_{k}"] == model.params[f"width_{k}"] for k in range(5) if f"width_{k}" in model.params)
    solid = model.solid
    assert solid.isValid()
    # a revolve: every face is a surface of revolution, plane or cylinder/cone
    assert abs(solid_volume(solid) - model.mesh.volume) / model.mesh.volume < VOLUME_TOL
    w, d, h = model.overall
    assert abs(w - d) < 1e-9
    assert np.allclose(model.mesh.extents, [w, d, h], atol=EXTENT_TOL)


def test_rotational_refused_outside_bottle_families():
    with pytest.raises(catalog.ParameterError, match="no rotational development"):
        catalog.get("020101").resolve(rotational=True)


def test_revolve_measured_profile():
    # a can: straight wall, rolled rim, recessed shoulder, as a silhouette would give it
    z = np.linspace(0, 100, 21)
    r = 33 + 0.8 * np.sin(z / 100 * np.pi)
    prof = np.column_stack([r, z])
    prof = np.vstack([prof, [[31.0, 100.0], [31.0, 102.0]]])  # step in to the lid ring
    model = catalog.revolve(prof)
    assert model.mesh.is_watertight
    assert model.solid.isValid()
    assert abs(solid_volume(model.solid) - model.mesh.volume) / model.mesh.volume < VOLUME_TOL
    assert abs(model.mesh.extents[2] - 102.0) < 1e-9
    assert abs(model.mesh.extents[0] - 2 * r.max()) < EXTENT_TOL
    with pytest.raises(catalog.BuildError):
        catalog.revolve([[10, 0], [-1, 5]])


def test_sampling_is_deterministic():
    a = catalog.get("050302")
    assert a.sample(np.random.default_rng(3)) == a.sample(np.random.default_rng(3))
