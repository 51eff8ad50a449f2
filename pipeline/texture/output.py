"""The texture stage's files: texture.png (sRGB), coverage.png and the textured GLB."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import trimesh
from PIL import Image

from catalog.model import GLTF_FROM_PRODUCT  # glTF: metres, Y up
from pipeline.texture.errors import TextureError
from pipeline.texture.surface import corner_normals


def srgb8(linear: np.ndarray) -> np.ndarray:
    """(..., 3) linear RGB in [0, 1] -> uint8 sRGB."""
    x = np.clip(np.asarray(linear, np.float32), 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.clip(np.rint(s * 255.0), 0, 255).astype(np.uint8)


def texture_image(linear: np.ndarray, size: int) -> np.ndarray:
    """(size, size, 3) uint8 sRGB of a baked (S, S, 3) linear texture, resized where S differs."""
    img = srgb8(linear)
    if img.shape[0] != size:
        interp = cv2.INTER_CUBIC if size > img.shape[0] else cv2.INTER_AREA
        img = cv2.resize(img, (size, size), interpolation=interp)
    return img


def write_png(path: Path, image: np.ndarray) -> None:
    """An RGB (or grey) uint8 image as PNG; `TextureError` where it cannot be written."""
    data = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    if not cv2.imwrite(str(path), data, [cv2.IMWRITE_PNG_COMPRESSION, 3]):
        raise TextureError(f"cannot write {path}")


def coverage_image(coverage: np.ndarray, size: int) -> np.ndarray:
    """The coverage flags at ``size`` px (nearest: the flags stay flags)."""
    if coverage.shape[0] == size:
        return coverage
    return cv2.resize(coverage, (size, size), interpolation=cv2.INTER_NEAREST)


def textured_mesh(mesh: trimesh.Trimesh, texture: np.ndarray, roughness: float) -> trimesh.Trimesh:
    """``mesh`` (with ``visual.uv``) carrying ``texture`` (uint8 sRGB) as the baseColorTexture of
    a metallic-roughness material (metallicFactor 0)."""
    material = trimesh.visual.material.PBRMaterial(
        name="product", baseColorTexture=Image.fromarray(texture), baseColorFactor=[255, 255, 255, 255],
        metallicFactor=0.0, roughnessFactor=float(roughness))
    V, F, uv, normals = _creased(mesh)
    out = trimesh.Trimesh(V, F, vertex_normals=normals, process=False)
    out.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    return out


def _creased(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, faces, uv, vertex normals) of ``mesh`` split where its corners' normals differ
    (the baker's normals, `corner_normals`: a box's edges stay sharp in any viewer, its faces
    flat, as the texture was baked)."""
    F = np.asarray(mesh.faces, np.int64)
    corners = np.hstack([np.asarray(mesh.vertices, float)[F].reshape(-1, 3),
                         np.asarray(mesh.visual.uv, float)[F].reshape(-1, 2), corner_normals(mesh).reshape(-1, 3)])
    _, first, inverse = np.unique(np.round(corners, 6), axis=0, return_index=True, return_inverse=True)
    c = corners[first]
    return c[:, :3], inverse.reshape(-1, 3), c[:, 3:5], c[:, 5:8]


def write_textured_glb(mesh: trimesh.Trimesh, texture: np.ndarray, roughness: float, path: Path,
                       metadata: dict | None = None) -> int:
    """A product-frame mesh (mm, Z up) with its texture as a GLB (metres, Y up); its size in bytes."""
    g = textured_mesh(mesh, texture, roughness)
    g.apply_transform(GLTF_FROM_PRODUCT)
    if metadata:
        g.metadata = dict(metadata)
    data = g.export(file_type="glb")
    Path(path).write_bytes(data)
    return len(data)
