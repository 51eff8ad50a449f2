"""USD files of the textured model (usd-core): the USDZ for AR viewers and the subdivision cage.

``model.usdz`` (ARKit's profile: AR Quick Look and other USDZ viewers): one layer, metres,
Y up (``metersPerUnit`` 1, ``upAxis`` Y; points by `catalog.model.GLTF_FROM_PRODUCT`), a
``Mesh`` with the catalog's faces as they are (quads kept), ``subdivisionScheme = none`` (a
render mesh, not a cage), faceVarying normals (`pipeline.texture.exports.corner_normals`: smooth
across UV seams, sharp at creases) and ``primvars:st``, faceVarying and indexed by the faces' UV
indices. The catalog's UVs are OBJ's convention (origin bottom left, v up), which is USD's for
``st`` as well, so they are written as they are (glTF's texture coordinates are the ones that
flip v; trimesh does that for the GLB). The material is a ``UsdPreviewSurface`` (metallic 0,
the caller's roughness) whose diffuse colour is a ``UsdUVTexture`` reading the texture (JPEG or
PNG, sRGB) through a ``UsdPrimvarReader_float2`` of ``st``; the texture lies inside the package
(`UsdUtils.CreateNewARKitUsdzPackage`). `arkit_errors` runs usd-core's ``ComplianceChecker``
with ``arkit=True`` (what ``usdchecker --arkit`` runs) on a file.

``model_cage.usda``: the Catmull-Clark control cage (`catalog.subd.SubdCage`) as a ``Mesh`` with
``subdivisionScheme = catmullClark``, its creases (``creaseIndices``, ``creaseLengths`` 2 for
each edge, ``creaseSharpnesses``; 10 is infinitely sharp, USD's and OpenSubdiv's convention)
and corners (``cornerIndices``, ``cornerSharpnesses``), in the same frame as the USDZ.

`write_exports` writes every textured file of the texture stage (this module's and
`pipeline.texture.exports`'s, which it imports) and returns the stage's output keys.
"""
from __future__ import annotations

import json
import tempfile
import warnings
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from pxr import Gf, Kind, Sdf, Usd, UsdGeom, UsdShade, UsdUtils, Vt

from catalog.errors import CatalogError
from catalog.model import GLTF_FROM_PRODUCT  # metres, Y up
from catalog.shape import DETAIL_STRIDE
from catalog.subd import subd_cage
from pipeline.texture.errors import TextureError
from pipeline.texture.exports import (CREASE_ANGLE_DEG, JPEG_QUALITY, TEXTURE_PX, EncodedTexture, check_roughness,
                                      corner_normals, encode_texture, glb_bytes, uv_polygon_mesh, write_lod_glbs, write_textured_obj)

#: The root prim of the files (their default prim) and the meshes' names below it.
ROOT = "/model"


def _metres_y_up(vertices: np.ndarray) -> np.ndarray:
    V = np.asarray(vertices, float)
    return V @ GLTF_FROM_PRODUCT[:3, :3].T + GLTF_FROM_PRODUCT[:3, 3]


def _new_stage(path: Path, metadata: Mapping[str, Any] | None):
    """A new stage at ``path``: metres, Y up, ``/model`` its default prim (a component)."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = UsdGeom.Xform.Define(stage, ROOT).GetPrim()
    Usd.ModelAPI(root).SetKind(Kind.Tokens.component)
    stage.SetDefaultPrim(root)
    if metadata:
        stage.GetRootLayer().customLayerData = {"capture_station": json.dumps(dict(metadata), sort_keys=True, default=str)}
    return stage


def _define_mesh(stage, name: str, vertices: np.ndarray, faces: list[list[int]], scheme: str):
    """A ``Mesh`` prim ``/model/NAME`` with the faces as they are (metres, Y up)."""
    mesh = UsdGeom.Mesh.Define(stage, f"{ROOT}/{name}")
    points = _metres_y_up(vertices)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([len(f) for f in faces]))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for f in faces for i in f]))
    mesh.CreateSubdivisionSchemeAttr(scheme)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    mesh.CreateDoubleSidedAttr(False)
    lo, hi = points.min(axis=0), points.max(axis=0)
    mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))
    return mesh


def _check_quad_mesh(quad_mesh: Any) -> None:
    if not getattr(quad_mesh, "has_uvs", False):
        raise TextureError("a USDZ needs a quad mesh with a UV layout (QuadMesh.uvs, face_uvs)")
    if len(quad_mesh.faces) == 0:
        raise TextureError("a USDZ needs a quad mesh with faces; this one has none")


def _render_mesh(stage, quad_mesh: Any, crease_deg: float):
    """The render mesh: faces, faceVarying normals and st (indexed by the faces' UV indices)."""
    mesh = _define_mesh(stage, "mesh", quad_mesh.vertices, quad_mesh.faces, UsdGeom.Tokens.none)
    rot = GLTF_FROM_PRODUCT[:3, :3] / np.cbrt(np.linalg.det(GLTF_FROM_PRODUCT[:3, :3]))
    normals = corner_normals(quad_mesh.vertices, quad_mesh.faces, crease_deg) @ rot.T
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(normals.astype(np.float32)))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.faceVarying)
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                 UsdGeom.Tokens.faceVarying)
    st.Set(Vt.Vec2fArray.FromNumpy(np.asarray(quad_mesh.uvs, np.float32)))
    st.SetIndices(Vt.IntArray([int(i) for f in quad_mesh.face_uvs for i in f]))
    return mesh


def _material(stage, texture_file: str, roughness: float):
    """``/model/materials/label``: a UsdPreviewSurface coloured by the texture through ``st``."""
    path = f"{ROOT}/materials/label"
    material = UsdShade.Material.Define(stage, path)
    reader = UsdShade.Shader.Define(stage, f"{path}/st_reader")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    image = UsdShade.Shader.Define(stage, f"{path}/texture")
    image.CreateIdAttr("UsdUVTexture")
    image.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(texture_file))
    image.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
        reader.CreateOutput("result", Sdf.ValueTypeNames.Float2))
    image.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
    for wrap in ("wrapS", "wrapT"):
        image.CreateInput(wrap, Sdf.ValueTypeNames.Token).Set("clamp")
    rgb = image.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surface = UsdShade.Shader.Define(stage, f"{path}/surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(rgb)
    surface.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(float(roughness))
    surface.CreateInput("useSpecularWorkflow", Sdf.ValueTypeNames.Int).Set(0)
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    return material


def write_usdz(quad_mesh: Any, texture: np.ndarray | EncodedTexture, path: Path,
               metadata: Mapping[str, Any] | None = None, roughness: float = 0.5, image_format: str = "JPEG",
               quality: int = JPEG_QUALITY, size: int | None = TEXTURE_PX,
               crease_deg: float = CREASE_ANGLE_DEG) -> int:
    """Write the textured quad mesh (a catalog QuadMesh with UVs, mm, Z up) as an ARKit USDZ
    (module docstring) with ``texture`` ((H, W, 3) uint8 sRGB, resized to ``size`` and encoded
    as ``image_format``; or already encoded) inside it; returns the file's size in bytes."""
    _check_quad_mesh(quad_mesh)
    roughness = check_roughness(roughness)
    encoded = texture if isinstance(texture, EncodedTexture) else encode_texture(texture, image_format, quality, size)
    path = Path(path)
    with tempfile.TemporaryDirectory(prefix=".usdz-", dir=path.parent) as tmp:
        image_name = f"texture.{encoded.extension}"
        (Path(tmp) / image_name).write_bytes(encoded.data)
        layer = Path(tmp) / "model.usdc"
        stage = _new_stage(layer, metadata)
        mesh = _render_mesh(stage, quad_mesh, crease_deg)
        UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(_material(stage, f"./{image_name}", roughness))
        stage.GetRootLayer().Save()
        path.unlink(missing_ok=True)
        if not UsdUtils.CreateNewARKitUsdzPackage(Sdf.AssetPath(str(layer)), str(path)):
            raise TextureError(f"{path}: usd-core could not write the USDZ package")
    return path.stat().st_size


def arkit_errors(path: Path) -> list[str]:
    """The ARKit compliance checker's errors and failed checks on a USD file (empty: compliant)."""
    with warnings.catch_warnings():
        # deprecated for usd-core's validation framework, which has none of the ARKit rules yet
        warnings.simplefilter("ignore", DeprecationWarning)
        checker = UsdUtils.ComplianceChecker(arkit=True)
        checker.CheckCompliance(str(path))
    return list(checker.GetErrors()) + list(checker.GetFailedChecks())


def write_cage_usd(cage: Any, path: Path, metadata: Mapping[str, Any] | None = None) -> int:
    """Write a subdivision cage (`catalog.subd.SubdCage`: mm, Z up) as a USD layer at ``path``
    (.usda text or .usdc binary, by its suffix): a Catmull-Clark ``Mesh`` with its creases and
    corners (module docstring); returns the file's size in bytes."""
    path = Path(path)
    if path.suffix not in (".usda", ".usdc", ".usd"):
        raise TextureError(f"{path}: a cage's USD file ends in .usda, .usdc or .usd")
    if len(getattr(cage, "faces", [])) == 0:
        raise TextureError("a subdivision cage needs faces; this one has none")
    path.unlink(missing_ok=True)
    stage = _new_stage(path, metadata)
    mesh = _define_mesh(stage, "cage", cage.vertices, cage.faces, UsdGeom.Tokens.catmullClark)
    mesh.CreateInterpolateBoundaryAttr(UsdGeom.Tokens.edgeAndCorner)
    indices, lengths, sharpness = cage.usd_creases()
    if len(lengths):
        mesh.CreateCreaseIndicesAttr(Vt.IntArray([int(i) for i in indices]))
        mesh.CreateCreaseLengthsAttr(Vt.IntArray([int(n) for n in lengths]))
        mesh.CreateCreaseSharpnessesAttr(Vt.FloatArray([float(s) for s in sharpness]))
    if len(cage.corners):
        mesh.CreateCornerIndicesAttr(Vt.IntArray([int(i) for i in cage.corners]))
        mesh.CreateCornerSharpnessesAttr(Vt.FloatArray([float(s) for s in cage.corner_sharpness]))
    stage.GetRootLayer().Save()
    return path.stat().st_size


# ---------------------------------------------------------------- every export of the stage
def _catalog_parts(model: Any) -> tuple[Any, dict[int, Any], Any, list[str]]:
    """(the quad mesh, its coarser detail levels by level, the subdivision cage, notes) of a
    catalog model; a level or the cage the catalog cannot make is left out with a note."""
    notes: list[str] = []
    lods: dict[int, Any] = {}
    for level in range(1, len(DETAIL_STRIDE)):
        try:
            lods[level] = model.quad_mesh_at(level)
        except CatalogError as exc:
            notes.append(f"textured level of detail {level}: not written ({exc})")
    try:
        cage = subd_cage(model)
    except CatalogError as exc:
        cage = None
        notes.append(f"subdivision cage: not written ({exc})")
    return model.quad_mesh, lods, cage, notes


def write_exports(out_dir: Path, mesh_uv: Any, texture: np.ndarray, model: Any = None,
                  metadata: Mapping[str, Any] | None = None, roughness: float = 0.5, image_format: str = "JPEG",
                  quality: int = JPEG_QUALITY, size: int | None = TEXTURE_PX) -> dict[str, Any]:
    """Every textured file of the texture stage into ``out_dir``, from the baked UV mesh
    (product frame, mm) and its ``texture`` ((H, W, 3) uint8 sRGB), and where the layout is the
    catalog's, its ``model`` (`catalog.model.Model`: the quad mesh, its detail levels, its cage):

    ``model_textured.glb`` and ``model_textured_lod<N>.glb`` (N: the catalog's detail levels
    1, 2, ...), one image encoded once for all; ``model.obj``, ``model.mtl``, ``model.png``;
    ``model.usdz``; ``model_cage.usda`` and ``model_cage.obj``. Without a model, the OBJ and
    USDZ are the UV mesh's triangles (`exports.uv_polygon_mesh`), and there are no levels of
    detail and no cage.

    Returns ``outputs`` (the stage's output keys -> file names), ``bytes`` (key -> size),
    ``lods`` (level -> path, triangles, bytes) and ``notes`` (what was left out, and why)."""
    out_dir = Path(out_dir)
    meta = dict(metadata or {})
    encoded = encode_texture(texture, image_format, quality, size)
    if model is not None:
        quad_mesh, levels, cage, notes = _catalog_parts(model)
    else:
        quad_mesh, levels, cage, notes = uv_polygon_mesh(mesh_uv), {}, None, []
    outputs = {"textured_glb": "model_textured.glb"}
    (out_dir / outputs["textured_glb"]).write_bytes(glb_bytes(mesh_uv, encoded, meta, roughness))
    lods = write_lod_glbs(levels, encoded, out_dir, "model_textured", meta, roughness)
    header = "capture-station textured model" + (f" {meta['archetype']}" if meta.get("archetype") else "")
    obj = write_textured_obj(quad_mesh, texture, out_dir, "model", header + "\nunits: mm, Z up, product frame", size)
    outputs.update({"textured_obj": obj["obj"].name, "mtl": obj["mtl"].name, "textured_png": obj["png"].name})
    outputs["usdz"] = "model.usdz"
    write_usdz(quad_mesh, encoded, out_dir / outputs["usdz"], meta, roughness)
    if cage is not None:
        outputs["cage_usd"] = "model_cage.usda"
        write_cage_usd(cage, out_dir / outputs["cage_usd"], meta)
        outputs["cage_obj"] = cage.write_obj(out_dir / "model_cage.obj", header + " subdivision cage\nunits: mm, Z up, "
                                             "product frame").name
    sizes = {k: (out_dir / name).stat().st_size for k, name in outputs.items()}
    return {"outputs": outputs, "bytes": sizes, "lods": lods, "notes": notes}
