"""The textured model's files: GLB (and its levels of detail) and OBJ + MTL + PNG.

A GLB is metres, Y up (`catalog.model.GLTF_FROM_PRODUCT`), with one PBR metallic-roughness
material: the baked texture as its ``baseColorTexture`` (embedded: a GLB is self-contained, so
every level of detail carries its own copy of the same image bytes), ``metallicFactor`` 0 and
``roughnessFactor`` from the caller (the stage's ``roughness``). The image is encoded once, as
JPEG (default; at `JPEG_QUALITY` a 2048 px label texture keeps its GLB well under 1.5 MB) or PNG,
and those bytes go into each GLB unchanged: trimesh builds the glTF, and its buffer hook swaps
in the encoded image (trimesh alone would re-encode a JPEG at quality 75).

Normals: the mesh comes split at its UV seams; its normals are computed on the welded surface
(`corner_normals`: the angle-weighted normals of the faces around a point that lie within
`CREASE_ANGLE_DEG` of the face's own), so that a seam on a smooth side does not show, and a
sharp edge (a cap's rim, a box's corner) stays sharp: a vertex whose corners disagree is split.

The OBJ (mm, Z up, product frame; quads kept) is the catalog's writer with its ``vt`` lines,
naming ``NAME.mtl``, whose one material (``Kd 1 1 1``) maps ``NAME.png``.
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np
import trimesh
from PIL import Image

from catalog.mesh import OBJ_MATERIAL, QuadMesh
from catalog.model import GLTF_FROM_PRODUCT  # glTF: metres, Y up
from pipeline.texture.errors import TextureError

#: Image formats a GLB's texture may take (every glTF viewer reads both).
IMAGE_FORMATS = ("JPEG", "PNG")
#: Side of the exported texture, px, unless the caller says otherwise.
TEXTURE_PX = 2048
#: JPEG quality of the exported texture (1..100): at 2048 px a label baked from a simulated
#: capture takes 0.28 MB, dense print with camera noise over the whole square 0.77 MB
#: (docs/texture.md, "Exports"), under the GLB's 1.5 MB.
JPEG_QUALITY = 90
#: Faces meeting at more than this (degrees) keep a sharp edge between them in the normals.
CREASE_ANGLE_DEG = 40.0
#: Two vertices closer than this (mm) are one point of the surface for the normals.
WELD_MM = 1e-4


@dataclass(frozen=True)
class EncodedTexture:
    """A texture image encoded for a file: its bytes, MIME type, file extension and size."""

    data: bytes
    mime: str
    extension: str
    width: int
    height: int


def check_texture(texture: Any, what: str = "texture") -> np.ndarray:
    """``texture`` as an (H, W, 3) uint8 array (sRGB), or a TextureError saying what it is."""
    arr = np.asarray(texture)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3 or min(arr.shape[:2]) < 1:
        raise TextureError(f"{what}: expected an (H, W, 3) uint8 sRGB image, got {arr.dtype} of shape {arr.shape}")
    return arr


def resize_texture(texture: np.ndarray, size: int | None) -> np.ndarray:
    """The texture at ``size`` x ``size`` px (area-averaged when smaller); as it is for None."""
    tex = check_texture(texture)
    if size is None or tex.shape[:2] == (size, size):
        return tex
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or not 1 <= size <= 16384:
        raise TextureError(f"texture size {size!r}: expected a whole number of pixels from 1 to 16384")
    shrink = size < max(tex.shape[:2])
    return cv2.resize(tex, (int(size), int(size)), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def encode_texture(texture: np.ndarray, image_format: str = "JPEG", quality: int = JPEG_QUALITY,
                   size: int | None = TEXTURE_PX) -> EncodedTexture:
    """The texture resized to ``size`` (`resize_texture`) and encoded as JPEG (baseline,
    4:2:0, at ``quality``) or PNG."""
    fmt = str(image_format).upper()
    if fmt not in IMAGE_FORMATS:
        raise TextureError(f"texture image format {image_format!r}: expected one of {', '.join(IMAGE_FORMATS)}")
    if isinstance(quality, bool) or not isinstance(quality, (int, np.integer)) or not 1 <= quality <= 100:
        raise TextureError(f"JPEG quality {quality!r}: expected a whole number from 1 to 100")
    tex = resize_texture(texture, size)
    buf = io.BytesIO()
    if fmt == "JPEG":
        Image.fromarray(tex).save(buf, "JPEG", quality=int(quality), optimize=True, subsampling="4:2:0")
        mime, ext = "image/jpeg", "jpg"
    else:
        Image.fromarray(tex).save(buf, "PNG", optimize=False, compress_level=6)
        mime, ext = "image/png", "png"
    return EncodedTexture(buf.getvalue(), mime, ext, int(tex.shape[1]), int(tex.shape[0]))


# ---------------------------------------------------------------- normals
def polygon_normals(vertices: np.ndarray, faces: list[list[int]]) -> np.ndarray:
    """(f, 3) unit normals of polygons (Newell's method; zero for a degenerate face)."""
    V = np.asarray(vertices, float)
    n = np.zeros((len(faces), 3))
    for k in sorted({len(f) for f in faces}):
        sel = np.array([i for i, f in enumerate(faces) if len(f) == k], dtype=np.int64)
        P = V[np.array([faces[i] for i in sel], dtype=np.int64)]
        n[sel] = np.cross(P, np.roll(P, -1, axis=1)).sum(axis=1)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 1e-20)


def _corner_angles(V: np.ndarray, faces: list[list[int]]) -> np.ndarray:
    """(c,) the angle of each face corner, corners in face order."""
    out = []
    for f in faces:
        P = V[f]
        a = np.roll(P, 1, axis=0) - P
        b = np.roll(P, -1, axis=0) - P
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-20)
        out.append(np.arccos(np.clip(cos, -1.0, 1.0)))
    return np.concatenate(out) if out else np.zeros(0)


def _same_point_pairs(point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every ordered pair (i, j) of corners at the same welded point (i == j included)."""
    order = np.argsort(point, kind="stable")
    _, start, count = np.unique(point[order], return_index=True, return_counts=True)
    group = np.repeat(np.arange(len(start)), count)           # group of each sorted corner
    k = count[group]                                          # pairs per sorted corner
    i = np.repeat(order, k)
    first = np.repeat(np.cumsum(k) - k, k)
    j = order[np.repeat(start[group], k) + np.arange(int(k.sum())) - first]
    return i, j


def corner_normals(vertices: np.ndarray, faces: list[list[int]], crease_deg: float = CREASE_ANGLE_DEG) -> np.ndarray:
    """(c, 3) a unit normal at every face corner (corners in face order): the angle-weighted mean
    of the normals of the faces at the same point (vertices within `WELD_MM` are one point)
    that lie within ``crease_deg`` of this face's normal."""
    V = np.asarray(vertices, float)
    fn = polygon_normals(V, faces)
    corner_face = np.repeat(np.arange(len(faces)), [len(f) for f in faces])
    corner_vert = np.concatenate([np.asarray(f, dtype=np.int64) for f in faces]) if faces else np.zeros(0, np.int64)
    _, point = np.unique(np.round(V / WELD_MM).astype(np.int64), axis=0, return_inverse=True)
    i, j = _same_point_pairs(point.reshape(-1)[corner_vert])
    ni, nj = fn[corner_face[i]], fn[corner_face[j]]
    keep = np.einsum("ij,ij->i", ni, nj) >= np.cos(np.radians(crease_deg)) - 1e-9
    weight = _corner_angles(V, faces)
    out = np.zeros((len(corner_face), 3))
    np.add.at(out, i[keep], nj[keep] * weight[j[keep], None])
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return np.where(length > 1e-20, out / np.maximum(length, 1e-20), fn[corner_face])


def _render_arrays(mesh_uv: trimesh.Trimesh, crease_deg: float):
    """(vertices, faces, uv, normals) of a UV mesh with a normal per vertex: vertices whose
    corners' normals differ (a sharp edge inside a UV island) are split."""
    faces = np.asarray(mesh_uv.faces, np.int64)
    V = np.asarray(mesh_uv.vertices, float)
    uv = np.asarray(mesh_uv.visual.uv, float)
    cn = corner_normals(V, faces.tolist(), crease_deg)
    key = np.column_stack([faces.reshape(-1), np.round(cn * 1000).astype(np.int64)])
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    src = faces.reshape(-1)[first]
    return V[src], inverse.reshape(-1, 3), uv[src], cn[first]


def _check_uv_mesh(mesh_uv: Any, what: str) -> None:
    if not isinstance(mesh_uv, trimesh.Trimesh) or len(mesh_uv.faces) == 0:
        raise TextureError(f"{what}: expected a trimesh.Trimesh with triangles, got {type(mesh_uv).__name__}")
    uv = getattr(mesh_uv.visual, "uv", None)
    if uv is None or np.shape(uv) != (len(mesh_uv.vertices), 2):
        raise TextureError(f"{what}: expected texture coordinates (visual.uv) for each of its "
                           f"{len(mesh_uv.vertices)} vertices, got {None if uv is None else np.shape(uv)}")


# ---------------------------------------------------------------- GLB
def _glb_mesh(mesh_uv: trimesh.Trimesh, encoded: EncodedTexture, roughness: float, crease_deg: float) -> trimesh.Trimesh:
    """The UV mesh in glTF's frame (metres, Y up) with its normals and its textured material."""
    V, F, uv, N = _render_arrays(mesh_uv, crease_deg)
    R = GLTF_FROM_PRODUCT[:3, :3]
    rot = R / np.cbrt(np.linalg.det(R))
    material = trimesh.visual.material.PBRMaterial(
        name=OBJ_MATERIAL, baseColorTexture=Image.open(io.BytesIO(encoded.data)),
        baseColorFactor=[255, 255, 255, 255], metallicFactor=0.0, roughnessFactor=float(roughness))
    return trimesh.Trimesh(V @ R.T + GLTF_FROM_PRODUCT[:3, 3], F, vertex_normals=N @ rot.T, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=uv, material=material))


def check_roughness(roughness: Any) -> float:
    """``roughness`` as a float in [0, 1], or a TextureError."""
    if isinstance(roughness, bool) or not isinstance(roughness, (int, float)) or not 0.0 <= roughness <= 1.0:
        raise TextureError(f"roughness {roughness!r}: expected a number from 0 to 1")
    return float(roughness)


def glb_bytes(mesh_uv: trimesh.Trimesh, encoded: EncodedTexture, metadata: Mapping[str, Any] | None = None,
              roughness: float = 0.5, crease_deg: float = CREASE_ANGLE_DEG) -> bytes:
    """A GLB of a product-frame UV mesh (mm, Z up) with ``encoded`` as its base colour texture,
    byte for byte; ``metadata`` the mesh's extras."""
    _check_uv_mesh(mesh_uv, "the mesh of a textured GLB")
    g = _glb_mesh(mesh_uv, encoded, check_roughness(roughness), crease_deg)
    if metadata:
        g.metadata = dict(metadata)
    padded = encoded.data + b"\0" * (-len(encoded.data) % 4)

    def same_image(buffer_items, tree) -> None:
        keys = list(buffer_items.keys())
        for image in tree.get("images", []):
            buffer_items[keys[image["bufferView"]]] = padded
            image["mimeType"] = encoded.mime

    return trimesh.exchange.gltf.export_glb(g, include_normals=True, buffer_postprocessor=same_image)


def write_textured_glb(mesh_uv: trimesh.Trimesh, texture: np.ndarray, path: Path,
                       metadata: Mapping[str, Any] | None = None, roughness: float = 0.5,
                       image_format: str = "JPEG", quality: int = JPEG_QUALITY, size: int | None = TEXTURE_PX) -> int:
    """Write a product-frame UV mesh (mm, Z up; ``visual.uv`` as trimesh has it, v up) to
    ``path`` as a GLB (metres, Y up) textured with ``texture`` ((H, W, 3) uint8 sRGB, resized to
    ``size`` px, encoded as ``image_format``); returns the file's size in bytes."""
    data = glb_bytes(mesh_uv, encode_texture(texture, image_format, quality, size), metadata, roughness)
    Path(path).write_bytes(data)
    return len(data)


def write_lod_glbs(levels: Mapping[int, Any], texture: np.ndarray | EncodedTexture, out_dir: Path,
                   stem: str = "model_textured", metadata: Mapping[str, Any] | None = None, roughness: float = 0.5,
                   image_format: str = "JPEG", quality: int = JPEG_QUALITY,
                   size: int | None = TEXTURE_PX) -> dict[str, dict[str, Any]]:
    """``<stem>_lod<N>.glb`` in ``out_dir`` for each detail level N of ``levels`` (N -> a UV
    trimesh, or a catalog QuadMesh with UVs), all textured with the same image (encoded once;
    each GLB embeds its copy). Returns per level its ``path`` (file name), ``triangles`` and
    ``bytes``."""
    encoded = texture if isinstance(texture, EncodedTexture) else encode_texture(texture, image_format, quality, size)
    out: dict[str, dict[str, Any]] = {}
    for level in sorted(levels):
        mesh = levels[level]
        if hasattr(mesh, "to_trimesh_uv"):
            mesh = mesh.to_trimesh_uv()
        name = f"{stem}_lod{int(level)}.glb"
        data = glb_bytes(mesh, encoded, {**(metadata or {}), "detail_level": int(level)}, roughness)
        (Path(out_dir) / name).write_bytes(data)
        out[str(int(level))] = {"path": name, "triangles": int(len(mesh.faces)), "bytes": len(data)}
    return out


# ---------------------------------------------------------------- OBJ + MTL + PNG
def uv_polygon_mesh(mesh_uv: trimesh.Trimesh) -> QuadMesh:
    """A catalog QuadMesh (triangles) of a UV trimesh: its vertices welded where they coincide
    (within `WELD_MM`), each corner keeping its UV; for the meshes without a catalog layout."""
    _check_uv_mesh(mesh_uv, "a UV mesh")
    V = np.asarray(mesh_uv.vertices, float)
    _, first, point = np.unique(np.round(V / WELD_MM).astype(np.int64), axis=0, return_index=True,
                                return_inverse=True)
    faces = np.asarray(mesh_uv.faces, np.int64)
    return QuadMesh(V[first], point.reshape(-1)[faces].tolist(), uvs=np.clip(np.asarray(mesh_uv.visual.uv, float), 0, 1),
                    face_uvs=faces.tolist())


def write_textured_obj(quad_mesh: Any, texture: np.ndarray, out_dir: Path, name: str = "model",
                       header: str = "", size: int | None = None) -> dict[str, Path]:
    """``NAME.obj`` (the catalog's writer: mm, Z up, quads kept, ``vt``; ``mtllib NAME.mtl``),
    ``NAME.mtl`` (material `catalog.mesh.OBJ_MATERIAL`: ``Kd 1 1 1``, ``map_Kd NAME.png``)
    and ``NAME.png`` (the texture, resized to ``size`` px where given). Returns the paths by
    kind (``obj``, ``mtl``, ``png``)."""
    if not getattr(quad_mesh, "has_uvs", False):
        raise TextureError("a textured OBJ needs a quad mesh with a UV layout (QuadMesh.uvs, face_uvs)")
    if not name or any(c in name for c in "/\\ \t\n"):
        raise TextureError(f"OBJ file name {name!r}: expected a plain file name without folders or spaces")
    tex = resize_texture(texture, size)
    out_dir = Path(out_dir)
    paths = {"obj": out_dir / f"{name}.obj", "mtl": out_dir / f"{name}.mtl", "png": out_dir / f"{name}.png"}
    quad_mesh.write_obj(paths["obj"], header=header, mtl=paths["mtl"].name)
    comments = [f"# {line}" for line in header.splitlines()] if header else []
    paths["mtl"].write_text("\n".join(comments + [
        f"newmtl {OBJ_MATERIAL}", "Ka 1.000 1.000 1.000", "Kd 1.000 1.000 1.000", "Ks 0.000 0.000 0.000",
        "d 1.0", "illum 1", f"map_Kd {paths['png'].name}"]) + "\n")
    if not cv2.imwrite(str(paths["png"]), cv2.cvtColor(tex, cv2.COLOR_RGB2BGR)):
        raise TextureError(f"{paths['png']}: the texture could not be written")
    return paths
