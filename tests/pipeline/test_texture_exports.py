"""The textured model's files (pipeline.texture.exports and .usd) on catalog models with the
catalog's UV layout and a synthetic label texture: each file read back by another library
(trimesh for GLB and OBJ, usd-core for USD) and compared with what was written (positions,
texture coordinates corner by corner, the image, the material), the USDZ through usd-core's
ARKit compliance checker, the cage's creases, and the sizes at 2048 px."""
from __future__ import annotations

import io
import json
import struct
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from PIL import Image
from pxr import Usd, UsdGeom, UsdShade, UsdUtils

import catalog
from catalog.model import GLTF_FROM_PRODUCT
from catalog.subd import subd_cage
from pipeline.texture.errors import TextureError
from pipeline.texture.exports import (TEXTURE_PX, encode_texture, uv_polygon_mesh, write_lod_glbs, write_textured_glb,
                                      write_textured_obj)
from pipeline.texture.usd import arkit_errors, write_cage_usd, write_exports, write_usdz
from sim.products import _print_layer, make_appearance

BOTTLE, BOX = "040102", "020101"
#: Targets at a 2048 px texture.
GLB_MAX_BYTES, USDZ_MAX_BYTES = 1_500_000, 2_000_000


def model(code: str):
    return catalog.build(code, catalog.get(code).defaults())


def label_texture(qm, size: int = TEXTURE_PX, seed: int = 3) -> np.ndarray:
    """A printed label laid on the mesh's islands: the simulated products' label on the sides,
    their cap print on the caps, the gutters grey (as a baker fills them)."""
    app = make_appearance(np.random.default_rng(seed), model(BOTTLE).mesh, "label")
    tex = np.full((size, size, 3), 90, np.uint8)
    for island in qm.islands:
        u0, v0, u1, v1 = island["rect"]
        x0, x1, y0, y1 = int(u0 * size), int(np.ceil(u1 * size)), int((1 - v1) * size), int(np.ceil((1 - v0) * size))
        img = app.side if island["name"].startswith("side") else app.cap
        tex[y0:y1, x0:x1] = cv2.resize(img, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    return tex


def busy_texture(size: int = TEXTURE_PX, seed: int = 7) -> np.ndarray:
    """A worst case for the sizes: dense print over the whole square and camera noise (sigma 3)."""
    rng = np.random.default_rng(seed)
    tex = np.full((size, size, 3), (200, 180, 150), np.uint8)
    for y in range(0, size, 256):
        for x in range(0, size, 512):
            _print_layer(tex, rng, (x, y, x + 512, y + 256), dense=True)
    return np.clip(tex + rng.normal(0, 3.0, tex.shape), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def bottle():
    m = model(BOTTLE)
    return m, label_texture(m.quad_mesh)


def glb_parts(data: bytes) -> tuple[dict, bytes]:
    """(the glTF JSON, the binary chunk) of a GLB."""
    magic, version, _ = struct.unpack_from("<4sII", data, 0)
    assert magic == b"glTF" and version == 2
    n_json, _ = struct.unpack_from("<II", data, 12)
    tree = json.loads(data[20:20 + n_json])
    n_bin, kind = struct.unpack_from("<II", data, 20 + n_json)
    assert kind == 0x004E4942
    return tree, data[28 + n_json:28 + n_json + n_bin]


def accessor(tree: dict, binary: bytes, index: int) -> np.ndarray:
    acc = tree["accessors"][index]
    view = tree["bufferViews"][acc["bufferView"]]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}[acc["type"]]
    dtype = {5126: np.float32, 5125: np.uint32, 5123: np.uint16}[acc["componentType"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    return np.frombuffer(binary, dtype, acc["count"] * width, start).reshape(acc["count"], width)


def image_bytes(tree: dict, binary: bytes) -> bytes:
    view = tree["bufferViews"][tree["images"][0]["bufferView"]]
    return binary[view.get("byteOffset", 0):view.get("byteOffset", 0) + view["byteLength"]]


def product_frame(points_m: np.ndarray) -> np.ndarray:
    """glTF / USD points (metres, Y up) back in the product frame (mm, Z up)."""
    inv = np.linalg.inv(GLTF_FROM_PRODUCT)
    return np.asarray(points_m, float) @ inv[:3, :3].T + inv[:3, 3]


def same_corners(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], mm: float = 1e-3,
                 uv: float = 2e-6) -> bool:
    """Whether two sets of (position mm, uv) pairs are the same, each pair of one within ``mm``
    and ``uv`` of a pair of the other (both ways)."""
    from scipy.spatial import cKDTree

    def covered(x, y) -> bool:
        px, tx = np.asarray(x[0], float), np.asarray(x[1], float)
        py, ty = np.asarray(y[0], float), np.asarray(y[1], float)
        _, k = cKDTree(np.column_stack([py, ty * 1000])).query(np.column_stack([px, tx * 1000]))
        return bool(np.abs(px - py[k]).max() <= mm and np.abs(tx - ty[k]).max() <= uv)

    return covered(a, b) and covered(b, a)


def quad_corners(qm) -> tuple[np.ndarray, np.ndarray]:
    return np.concatenate([qm.vertices[f] for f in qm.faces]), np.concatenate([qm.uvs[t] for t in qm.face_uvs])


# ---------------------------------------------------------------- GLB
def test_glb_reimports_with_its_texture_material_and_uvs(bottle, tmp_path):
    m, tex = bottle
    mesh_uv = m.quad_mesh.to_trimesh_uv()
    path = tmp_path / "model_textured.glb"
    size = write_textured_glb(mesh_uv, tex, path, {"archetype": BOTTLE}, roughness=0.3)
    assert size == path.stat().st_size
    scene = trimesh.load(path)
    (geom,) = scene.geometry.values()
    mat = geom.visual.material
    assert isinstance(mat, trimesh.visual.material.PBRMaterial)
    assert mat.baseColorTexture.size == (TEXTURE_PX, TEXTURE_PX)
    assert mat.metallicFactor == 0.0 and mat.roughnessFactor == pytest.approx(0.3)
    back = np.asarray(mat.baseColorTexture.convert("RGB"))
    err = np.abs(back.astype(int) - tex.astype(int))
    assert err.mean() < 2.0 and np.percentile(err, 99) < 25          # JPEG, not another image
    # the same surface points with the same texture coordinates (trimesh's convention both ways)
    got = (product_frame(geom.vertices), geom.visual.uv)
    assert same_corners(got, (mesh_uv.vertices, mesh_uv.visual.uv))
    assert np.allclose(product_frame(geom.vertices).min(axis=0), m.mesh.bounds[0], atol=1e-3)
    tree, binary = glb_parts(path.read_bytes())
    assert tree["images"][0]["mimeType"] == "image/jpeg"
    assert image_bytes(tree, binary).rstrip(b"\0") == encode_texture(tex).data.rstrip(b"\0")
    assert tree["meshes"][0]["extras"]["archetype"] == BOTTLE
    pbr = tree["materials"][0]["pbrMetallicRoughness"]
    assert pbr["metallicFactor"] == 0.0 and "baseColorTexture" in pbr


def test_glb_normals_are_smooth_across_uv_seams_and_sharp_at_the_rims(bottle, tmp_path):
    m, tex = bottle
    path = tmp_path / "m.glb"
    write_textured_glb(m.quad_mesh.to_trimesh_uv(), tex, path, size=256)
    tree, binary = glb_parts(path.read_bytes())
    attrs = tree["meshes"][0]["primitives"][0]["attributes"]
    P = product_frame(accessor(tree, binary, attrs["POSITION"]))
    N = accessor(tree, binary, attrs["NORMAL"]) @ (np.linalg.inv(GLTF_FROM_PRODUCT)[:3, :3] * 1e-3).T
    assert np.allclose(np.linalg.norm(N, axis=1), 1.0, atol=1e-4)
    key = np.round(P, 3)
    _, point, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    point = point.reshape(-1)
    smooth = sharp = 0
    for p in np.nonzero(count > 1)[0]:
        n = N[point == p]
        spread = np.degrees(np.arccos(np.clip(n @ n[0], -1, 1))).max()
        horizontal = abs(n[:, 2]).max() < 0.3            # a point of the side: only side normals there
        if horizontal:
            assert spread < 0.05                          # the side's seam does not show (float32)
            smooth += 1
        elif spread > 40:
            sharp += 1                                    # a rim: the side's and the cap's normals
    assert smooth > 5 and sharp > 20


def test_gltf_texture_coordinates_point_at_the_right_texels(tmp_path):
    """glTF's texcoords put the image's top row at v = 0: a quad whose UVs (v up) lie in the
    bottom-left quadrant samples the image's bottom-left colour in the raw GLB."""
    quad = trimesh.Trimesh([[0, 0, 0], [10, 0, 0], [10, 0, 10], [0, 0, 10]], [[0, 1, 2], [0, 2, 3]], process=False)
    quad.visual = trimesh.visual.TextureVisuals(uv=np.array([[0.1, 0.1], [0.4, 0.1], [0.4, 0.4], [0.1, 0.4]]))
    tex = np.zeros((64, 64, 3), np.uint8)
    tex[:32, :32], tex[:32, 32:], tex[32:, :32], tex[32:, 32:] = (255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0)
    path = tmp_path / "q.glb"
    write_textured_glb(quad, tex, path, image_format="PNG", size=None)
    tree, binary = glb_parts(path.read_bytes())
    uv = accessor(tree, binary, tree["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"])
    img = np.asarray(Image.open(io.BytesIO(image_bytes(tree, binary))).convert("RGB"))
    for u, v in uv:
        assert tuple(img[int(v * 64), int(u * 64)]) == (0, 0, 255)   # bottom left: blue


def test_levels_of_detail_share_one_texture_each_self_contained(bottle, tmp_path):
    m, tex = bottle
    levels = {1: m.quad_mesh_at(1), 2: m.quad_mesh_at(2)}
    recs = write_lod_glbs(levels, tex, tmp_path, metadata={"archetype": BOTTLE})
    assert sorted(recs) == ["1", "2"]
    assert recs["1"]["triangles"] > recs["2"]["triangles"] and recs["2"]["triangles"] < len(m.quad_mesh.triangles())
    images = set()
    for level, rec in recs.items():
        data = (tmp_path / rec["path"]).read_bytes()
        assert rec["path"] == f"model_textured_lod{level}.glb" and rec["bytes"] == len(data)
        tree, binary = glb_parts(data)
        images.add(image_bytes(tree, binary))
        (geom,) = trimesh.load(tmp_path / rec["path"]).geometry.values()
        assert geom.visual.material.baseColorTexture.size == (TEXTURE_PX, TEXTURE_PX)
        ref = levels[int(level)].to_trimesh_uv()
        assert same_corners((product_frame(geom.vertices), geom.visual.uv), (ref.vertices, ref.visual.uv))
    assert len(images) == 1


# ---------------------------------------------------------------- OBJ + MTL + PNG
def test_obj_mtl_png_reimport_with_the_texture(bottle, tmp_path):
    m, tex = bottle
    qm = m.quad_mesh
    paths = write_textured_obj(qm, tex, tmp_path, header="test bottle")
    assert [p.name for p in paths.values()] == ["model.obj", "model.mtl", "model.png"]
    mtl = paths["mtl"].read_text().splitlines()
    assert "Kd 1.000 1.000 1.000" in mtl and "map_Kd model.png" in mtl and any(s.startswith("newmtl ") for s in mtl)
    obj = paths["obj"].read_text().splitlines()
    assert "mtllib model.mtl" in obj
    faces = [s.split()[1:] for s in obj if s.startswith("f ")]
    assert sum(len(f) == 4 for f in faces) == qm.n_quads and all("/" in c for f in faces for c in f)
    assert np.array_equal(cv2.imread(str(paths["png"]))[..., ::-1], tex)
    loaded = trimesh.load(paths["obj"], process=False)
    assert loaded.visual.material.image.size == (TEXTURE_PX, TEXTURE_PX)
    assert same_corners((loaded.vertices, loaded.visual.uv), quad_corners(qm))


# ---------------------------------------------------------------- USDZ
def test_usdz_mesh_st_material_and_arkit_compliance(bottle, tmp_path):
    m, tex = bottle
    qm = m.quad_mesh
    path = tmp_path / "model.usdz"
    size = write_usdz(qm, tex, path, {"archetype": BOTTLE}, roughness=0.4)
    assert size == path.stat().st_size
    assert arkit_errors(path) == []
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetDefaultPrim().GetPath() == "/model"
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/model/mesh"))
    assert list(mesh.GetFaceVertexCountsAttr().Get()) == [len(f) for f in qm.faces]     # quads kept
    assert list(mesh.GetFaceVertexIndicesAttr().Get()) == [i for f in qm.faces for i in f]
    assert mesh.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.none
    assert np.allclose(product_frame(np.array(mesh.GetPointsAttr().Get())), qm.vertices, atol=1e-4)
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying
    corners = np.array(st.ComputeFlattened())
    assert np.allclose(corners, np.concatenate([qm.uvs[t] for t in qm.face_uvs]), atol=1e-6)
    normals = np.array(mesh.GetNormalsAttr().Get())
    assert mesh.GetNormalsInterpolation() == UsdGeom.Tokens.faceVarying and len(normals) == len(corners)
    material, _ = UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()
    surface = material.ComputeSurfaceSource()[0]
    assert surface.GetIdAttr().Get() == "UsdPreviewSurface"
    assert surface.GetInput("metallic").Get() == 0.0 and surface.GetInput("roughness").Get() == pytest.approx(0.4)
    texture = surface.GetInput("diffuseColor").GetConnectedSources()[0][0].source
    assert UsdShade.Shader(texture).GetIdAttr().Get() == "UsdUVTexture"
    asset = UsdShade.Shader(texture).GetInput("file").Get()
    assert asset.resolvedPath.endswith("[texture.jpg]")
    with zipfile.ZipFile(path) as zf:
        assert sorted(zf.namelist()) == ["model.usdc", "texture.jpg"]
        assert Image.open(io.BytesIO(zf.read("texture.jpg"))).size == (TEXTURE_PX, TEXTURE_PX)


def test_usdz_and_glb_agree_corner_by_corner(bottle, tmp_path):
    """USD's st and the GLB's texture coordinates (both read back) put every corner at the
    same texel: the st convention (v up, as OBJ) is the same, no flip is missing."""
    m, tex = bottle
    write_usdz(m.quad_mesh, tex, tmp_path / "m.usdz", size=256)
    write_textured_glb(m.quad_mesh.to_trimesh_uv(), tex, tmp_path / "m.glb", size=256)
    stage = Usd.Stage.Open(str(tmp_path / "m.usdz"))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/model/mesh"))
    pts = product_frame(np.array(mesh.GetPointsAttr().Get()))[np.array(mesh.GetFaceVertexIndicesAttr().Get())]
    st = np.array(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st").ComputeFlattened())
    (geom,) = trimesh.load(tmp_path / "m.glb").geometry.values()
    assert same_corners((pts, st), (product_frame(geom.vertices), geom.visual.uv))


def test_the_arkit_checker_finds_a_non_compliant_package(tmp_path):
    """arkit_errors is not vacuous: a texture format AR Quick Look does not read is an error."""
    cv2.imwrite(str(tmp_path / "texture.bmp"), np.zeros((8, 8, 3), np.uint8))
    from pxr import Sdf
    stage = Usd.Stage.CreateNew(str(tmp_path / "bad.usdc"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/m").GetPrim())
    shader = UsdShade.Shader.Define(stage, "/m/look/texture")
    shader.CreateIdAttr("UsdUVTexture")
    shader.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath("./texture.bmp"))
    stage.GetRootLayer().Save()
    assert UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(tmp_path / "bad.usdc")), str(tmp_path / "bad.usdz"))
    errors = arkit_errors(tmp_path / "bad.usdz")
    assert any("bmp" in e for e in errors)


# ---------------------------------------------------------------- the subdivision cage
def test_cage_usd_has_catmull_clark_creases_and_corners(tmp_path):
    cage = subd_cage(model(BOX))
    assert len(cage.creases) and len(cage.corners)
    write_cage_usd(cage, tmp_path / "model_cage.usda")
    stage = Usd.Stage.Open(str(tmp_path / "model_cage.usda"))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/model/cage"))
    assert mesh.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.catmullClark
    assert list(mesh.GetFaceVertexCountsAttr().Get()) == [len(f) for f in cage.faces]
    assert np.allclose(product_frame(np.array(mesh.GetPointsAttr().Get())), cage.vertices, atol=1e-4)
    assert list(mesh.GetCreaseIndicesAttr().Get()) == cage.creases.ravel().tolist()
    assert list(mesh.GetCreaseLengthsAttr().Get()) == [2] * len(cage.creases)
    assert np.allclose(mesh.GetCreaseSharpnessesAttr().Get(), cage.crease_sharpness)
    assert list(mesh.GetCornerIndicesAttr().Get()) == cage.corners.tolist()
    assert np.allclose(mesh.GetCornerSharpnessesAttr().Get(), cage.corner_sharpness)
    assert "catmullClark" in (tmp_path / "model_cage.usda").read_text()


# ---------------------------------------------------------------- sizes, the stage's set, bad input
def test_sizes_at_2048_px_stay_under_the_targets(bottle, tmp_path):
    m, _ = bottle
    tex = busy_texture()
    glb = write_textured_glb(m.quad_mesh.to_trimesh_uv(), tex, tmp_path / "m.glb")
    usdz = write_usdz(m.quad_mesh, tex, tmp_path / "m.usdz")
    assert glb <= GLB_MAX_BYTES and usdz <= USDZ_MAX_BYTES, (glb, usdz)
    assert glb > 300_000                # the texture is in it, at 2048 px


def test_write_exports_with_the_catalog_model_and_without(bottle, tmp_path):
    m, tex = bottle
    (tmp_path / "a").mkdir()
    rec = write_exports(tmp_path / "a", m.quad_mesh.to_trimesh_uv(), tex, m, {"archetype": BOTTLE}, size=512)
    assert set(rec["outputs"]) == {"textured_glb", "textured_obj", "mtl", "textured_png", "usdz",
                                   "cage_usd", "cage_obj"}
    assert all((tmp_path / "a" / name).stat().st_size == rec["bytes"][k] for k, name in rec["outputs"].items())
    assert sorted(rec["lods"]) == ["1", "2"] and rec["notes"] == []
    assert "# crease" in (tmp_path / "a" / "model_cage.obj").read_text()
    # a mesh without the catalog's layout (box-projection charts): triangles, no levels, no cage
    from pipeline.texture.atlas import chart_atlas
    charts = chart_atlas(m.mesh, 512)
    (tmp_path / "b").mkdir()
    rec = write_exports(tmp_path / "b", charts, tex, None, size=512)
    assert set(rec["outputs"]) == {"textured_glb", "textured_obj", "mtl", "textured_png", "usdz"}
    assert rec["lods"] == {} and arkit_errors(tmp_path / "b" / "model.usdz") == []
    poly = uv_polygon_mesh(charts)
    assert len(poly.vertices) == len(m.mesh.vertices) and len(poly.faces) == len(charts.faces)
    loaded = trimesh.load(tmp_path / "b" / "model.obj", process=False)
    assert same_corners((loaded.vertices, loaded.visual.uv), (charts.vertices, charts.visual.uv))


def test_bad_inputs_are_named(bottle, tmp_path):
    m, tex = bottle
    mesh_uv = m.quad_mesh.to_trimesh_uv()
    with pytest.raises(TextureError, match="texture: expected an \\(H, W, 3\\) uint8"):
        write_textured_glb(mesh_uv, tex.astype(np.float32), tmp_path / "a.glb")
    with pytest.raises(TextureError, match="image format 'WEBP'"):
        write_textured_glb(mesh_uv, tex, tmp_path / "a.glb", image_format="WEBP")
    with pytest.raises(TextureError, match="roughness 2"):
        write_textured_glb(mesh_uv, tex, tmp_path / "a.glb", roughness=2)
    with pytest.raises(TextureError, match="visual.uv"):
        write_textured_glb(trimesh.Trimesh(m.mesh.vertices, m.mesh.faces), tex, tmp_path / "a.glb")
    with pytest.raises(TextureError, match="UV layout"):
        write_textured_obj(m.quad_mesh.untextured(), tex, tmp_path)
    with pytest.raises(TextureError, match="UV layout"):
        write_usdz(m.quad_mesh.untextured(), tex, tmp_path / "a.usdz")
    with pytest.raises(TextureError, match=r"\.usda, \.usdc or \.usd"):
        write_cage_usd(subd_cage(m), tmp_path / "cage.obj")
    assert not any(Path(tmp_path).iterdir())
