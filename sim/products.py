"""Products for the simulated rig: catalog archetypes, random catalog products, any mesh file,
and the materials that dress them.

A :class:`Product` is a mesh in the product frame (mm, base on z = 0, vertical axis Z, centred
on the Z axis, front face toward -Y) with what is known about it (archetype code and parameters
for catalog products, the source file for meshes). An :class:`Appearance` is how it looks:
``label`` (a printed wrap-around label of colour blocks and text on a plastic body), ``glossy``
(shiny plastic with print), ``matte`` (cardboard-like print) or ``low_texture`` (one plain
colour, the hard case for feature matching). Meshes bring no texture of their own here, so every
product gets a procedural one; ``low_texture`` is the only plain one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import trimesh

from sim.errors import ProductError

APPEARANCE_KINDS = ("label", "glossy", "matte", "low_texture")
_KIND_WEIGHTS = (0.4, 0.25, 0.2, 0.15)
MESH_SUFFIXES = (".ply", ".obj", ".stl", ".glb", ".gltf", ".off")
#: Largest product extent the plate takes, mm (the plate is 440 mm across).
MAX_EXTENT_MM = 420.0
MIN_EXTENT_MM = 2.0


@dataclass
class Product:
    """A product to capture. mesh: product frame, mm."""

    mesh: trimesh.Trimesh
    name: str
    source: str
    archetype: str | None = None
    parameters: dict[str, float] | None = None

    def footprint_radius(self) -> float:
        """Largest distance of the mesh from the Z axis, mm."""
        return float(np.max(np.linalg.norm(self.mesh.vertices[:, :2], axis=1)))


@dataclass
class Appearance:
    """Surface look of a product. Textures are (h, w, 3) uint8 RGB: ``side`` wraps around the
    vertical axis (u = azimuth, v = height), ``cap`` is projected from above onto near-horizontal
    faces. ``None`` textures mean a plain ``base_colour``."""

    kind: str
    base_colour: tuple[float, float, float]
    roughness: float
    metallic: float = 0.0
    side: np.ndarray | None = field(default=None, repr=False)
    cap: np.ndarray | None = field(default=None, repr=False)

    def to_json(self) -> dict:
        return {"kind": self.kind, "base_colour": [round(c, 4) for c in self.base_colour],
                "roughness": round(self.roughness, 4), "metallic": self.metallic}


def _normalise(mesh: trimesh.Trimesh, what: str) -> trimesh.Trimesh:
    """Rest ``mesh`` on z = 0, centred on the Z axis (its bounding box centre), after checks."""
    if mesh.vertices.size == 0 or mesh.faces.size == 0:
        raise ProductError(f"{what}: the mesh has no triangles")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ProductError(f"{what}: the mesh has non-finite vertex coordinates")
    ext = float(np.max(mesh.extents))
    if ext < MIN_EXTENT_MM:
        raise ProductError(f"{what}: largest extent is {ext:.4g}, expected millimetres "
                           f"({MIN_EXTENT_MM:g}..{MAX_EXTENT_MM:g}); is the mesh in metres?")
    if ext > MAX_EXTENT_MM:
        raise ProductError(f"{what}: largest extent is {ext:.4g} mm, the plate takes at most "
                           f"{MAX_EXTENT_MM:g} mm; is the mesh in millimetres?")
    lo, hi = mesh.bounds
    mesh = mesh.copy()
    mesh.apply_translation([-(lo[0] + hi[0]) / 2.0, -(lo[1] + hi[1]) / 2.0, -lo[2]])
    return mesh


def from_mesh_file(path: str | Path) -> Product:
    """A product from a mesh file (PLY, OBJ, STL, OFF in mm, Z up; GLB/glTF in metres, Y up, as
    glTF defines), rested on the plate and centred."""
    path = Path(path)
    if not path.is_file():
        raise ProductError(f"mesh file {path} does not exist")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ProductError(f"mesh file {path}: unsupported type '{path.suffix}', expected one of "
                           f"{', '.join(MESH_SUFFIXES)}")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise ProductError(f"mesh file {path} cannot be read: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh):
        raise ProductError(f"mesh file {path} holds no triangle mesh")
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)  # drop file visuals
    if path.suffix.lower() in (".glb", ".gltf"):
        T = np.eye(4)
        T[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # glTF Y up -> Z up
        T[:3, :3] *= 1000.0  # metres -> mm
        mesh.apply_transform(T)
    return Product(_normalise(mesh, f"mesh file {path}"), path.stem, str(path))


def _catalog():
    try:
        import catalog
    except ImportError as exc:  # pragma: no cover - the package is part of this distribution
        raise ProductError(f"the archetype catalog cannot be imported: {exc}") from exc
    for name in ("get", "build", "archetypes"):
        if not hasattr(catalog, name):
            raise ProductError(f"the archetype catalog has no '{name}' function in this version")
    return catalog


def from_archetype(code: str, params: Mapping[str, float] | None = None) -> Product:
    """A catalog product: archetype ``code`` at its defaults, overridden by ``params`` (mm)."""
    cat = _catalog()
    try:
        arch = cat.get(code)
    except Exception as exc:
        codes = ", ".join(a.code for a in cat.archetypes())
        raise ProductError(f"unknown archetype '{code}'; the catalog has {codes}") from exc
    values = dict(arch.defaults())
    unknown = sorted(set(params or {}) - set(values))
    if unknown:
        raise ProductError(f"archetype {code} has no parameter(s) {unknown}; its parameters are "
                           f"{', '.join(sorted(values))}")
    values.update({k: float(v) for k, v in (params or {}).items()})
    return _build(cat, arch, values)


def random_product(rng: np.random.Generator) -> Product:
    """A random archetype of the catalog with random in-range parameters."""
    cat = _catalog()
    archs = list(cat.archetypes())
    if not archs:
        raise ProductError("the archetype catalog is empty")
    arch = archs[int(rng.integers(len(archs)))]
    return _build(cat, arch, dict(arch.sample(rng)))


def _build(cat: Any, arch: Any, values: dict[str, float]) -> Product:
    try:
        model = cat.build(arch.code, values)
    except Exception as exc:
        raise ProductError(f"archetype {arch.code} cannot be built with {values}: {exc}") from exc
    mesh = model.mesh
    return Product(_normalise(mesh, f"archetype {arch.code}"), f"{arch.code} {arch.name}",
                   f"catalog:{arch.code}", arch.code, {k: float(v) for k, v in model.params.items()})


def from_trimesh(mesh: trimesh.Trimesh, name: str = "mesh", archetype: str | None = None,
                 parameters: dict[str, float] | None = None) -> Product:
    """A product from an in-memory mesh in mm (rested and centred)."""
    return Product(_normalise(mesh, name), name, f"mesh:{name}", archetype, parameters)


# ---------------------------------------------------------------- appearance


def _hsv(rng: np.random.Generator, s: tuple[float, float], v: tuple[float, float]) -> tuple[float, float, float]:
    import colorsys

    return colorsys.hsv_to_rgb(float(rng.uniform()), float(rng.uniform(*s)), float(rng.uniform(*v)))


def _u8(c: tuple[float, float, float]) -> tuple[int, int, int]:
    return tuple(int(round(255 * x)) for x in c)


_SYLLABLES = ("ka", "lo", "mi", "ra", "ven", "to", "su", "ex", "pro", "vi", "na", "tor", "el", "zu",
              "bio", "max", "fresh", "ul", "tra", "ol", "ix", "ne", "do", "sa", "gel", "pur")


def _word(rng: np.random.Generator) -> str:
    return "".join(_SYLLABLES[int(i)] for i in rng.integers(len(_SYLLABLES), size=int(rng.integers(1, 4))))


def _print_layer(img: np.ndarray, rng: np.random.Generator, area: tuple[int, int, int, int], dense: bool) -> None:
    """Print colour blocks, text lines and a barcode into ``img`` within ``area`` (x0, y0, x1, y1)."""
    import cv2

    x0, y0, x1, y1 = area
    w, h = x1 - x0, y1 - y0
    if w < 8 or h < 8:
        return
    for _ in range(int(rng.integers(3, 7 if dense else 4))):
        bw, bh = int(rng.uniform(0.08, 0.35) * w), int(rng.uniform(0.08, 0.4) * h)
        bx, by = x0 + int(rng.uniform(0, w - bw)), y0 + int(rng.uniform(0, h - bh))
        colour = _u8(_hsv(rng, (0.3, 1.0), (0.3, 1.0)))
        if rng.uniform() < 0.3:
            cv2.ellipse(img, (bx + bw // 2, by + bh // 2), (bw // 2, bh // 2), 0, 0, 360, colour, -1, cv2.LINE_AA)
        else:
            cv2.rectangle(img, (bx, by), (bx + bw, by + bh), colour, -1)
    fonts = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_COMPLEX)
    for _ in range(int(rng.integers(4, 10 if dense else 6))):
        text = " ".join(_word(rng) for _ in range(int(rng.integers(1, 4))))
        text = text.upper() if rng.uniform() < 0.5 else text
        scale = float(rng.uniform(0.5, 2.4)) * h / 400.0
        thick = max(1, int(round(scale * rng.uniform(1.0, 3.0))))
        font = fonts[int(rng.integers(len(fonts)))]
        org = (x0 + int(rng.uniform(0, 0.7) * w), y0 + int(rng.uniform(0.1, 1.0) * h))
        dark = rng.uniform() < 0.7
        colour = _u8(_hsv(rng, (0.0, 0.9), (0.0, 0.35) if dark else (0.8, 1.0)))
        cv2.putText(img, text, org, font, max(scale, 0.3), colour, thick, cv2.LINE_AA)
    if rng.uniform() < 0.6:  # barcode
        bw, bh = int(0.12 * w), int(0.18 * h)
        bx, by = x0 + int(rng.uniform(0, w - bw)), y0 + int(rng.uniform(0, h - bh))
        cv2.rectangle(img, (bx - 4, by - 4), (bx + bw + 4, by + bh + 4), (250, 250, 250), -1)
        x = bx
        while x < bx + bw:
            lw = int(rng.integers(1, 4))
            if rng.uniform() < 0.55:
                cv2.rectangle(img, (x, by), (x + lw - 1, by + bh), (20, 20, 20), -1)
            x += lw


def _speckle(shape: tuple[int, int], rng: np.random.Generator, amplitude: float) -> np.ndarray:
    """Smooth random luminance variation (printing, grain), (h, w) float32 around 0."""
    import cv2

    h, w = shape
    small = rng.standard_normal((max(h // 8, 2), max(w // 8, 2))).astype(np.float32)
    big = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    fine = rng.standard_normal((h, w)).astype(np.float32) * 0.5
    return amplitude * (big + fine)


def make_appearance(rng: np.random.Generator, mesh: trimesh.Trimesh, kind: str | None = None) -> Appearance:
    """A random appearance for ``mesh`` (kind drawn from APPEARANCE_KINDS unless given)."""
    if kind is None:
        kind = APPEARANCE_KINDS[int(rng.choice(len(APPEARANCE_KINDS), p=_KIND_WEIGHTS))]
    if kind not in APPEARANCE_KINDS:
        raise ProductError(f"unknown appearance '{kind}'; expected one of {', '.join(APPEARANCE_KINDS)}")
    ext = mesh.extents
    circumference = math.pi * max(float(ext[0] + ext[1]) / 2.0, 1.0)
    height = max(float(ext[2]), 1.0)
    tw = 1024
    th = int(np.clip(round(tw * height / circumference), 256, 2048))
    if kind == "low_texture":
        base = _hsv(rng, (0.0, 0.6), (0.35, 0.95))
        return Appearance(kind, base, float(rng.uniform(0.45, 0.7)))
    if kind == "label":
        base = _hsv(rng, (0.2, 0.9), (0.3, 1.0))
        roughness, metallic = float(rng.uniform(0.35, 0.6)), 0.0
    elif kind == "glossy":
        base = _hsv(rng, (0.5, 1.0), (0.4, 1.0))
        roughness, metallic = float(rng.uniform(0.12, 0.28)), 0.0
    else:  # matte
        base = _hsv(rng, (0.1, 0.7), (0.4, 0.95))
        roughness, metallic = float(rng.uniform(0.8, 0.95)), 0.0
    side = np.empty((th, tw, 3), np.float32)
    side[:] = np.array(_u8(base), np.float32)
    side += _speckle((th, tw), rng, 4.0)[..., None]
    side = np.clip(side, 0, 255).astype(np.uint8)
    if kind == "label":
        v0, v1 = rng.uniform(0.12, 0.35), rng.uniform(0.6, 0.88)
        y0, y1 = int((1 - v1) * th), int((1 - v0) * th)  # image rows run top-down
        side[y0:y1] = _u8(_hsv(rng, (0.0, 0.5), (0.75, 1.0)))
        _print_layer(side, rng, (0, y0, tw, y1), dense=True)
    elif kind == "glossy":
        _print_layer(side, rng, (0, int(0.15 * th), tw, int(0.85 * th)), dense=False)
    else:
        _print_layer(side, rng, (0, 0, tw, th), dense=True)
    cap = np.empty((512, 512, 3), np.float32)
    cap[:] = np.array(_u8(base), np.float32)
    cap += _speckle((512, 512), rng, 6.0)[..., None]
    cap = np.clip(cap, 0, 255).astype(np.uint8)
    if kind != "glossy":
        _print_layer(cap, rng, (64, 64, 448, 448), dense=False)
    return Appearance(kind, (1.0, 1.0, 1.0), roughness, metallic, side, cap)


#: Faces steeper than this (|n_z| above) take the cap texture, projected from above.
CAP_NZ = 0.75
#: Corners of faces bent more than this from the smooth vertex normal keep the face normal.
CREASE_DEG = 35.0


def texture_layout(mesh: trimesh.Trimesh) -> dict[str, dict[str, np.ndarray]]:
    """Per-corner geometry for rendering, split into ``side`` and ``cap`` faces: for each part
    ``positions`` (3n, 3) mm, ``normals`` (3n, 3) (smooth, creased at CREASE_DEG) and ``uv``
    (3n, 2): cylindrical (azimuth, height) on the side, planar from above on the caps."""
    faces = mesh.faces
    fn = mesh.face_normals
    vn = mesh.vertex_normals[faces]  # (f, 3, 3)
    cos_crease = math.cos(math.radians(CREASE_DEG))
    keep = np.einsum("fij,fj->fi", vn, fn) >= cos_crease
    normals = np.where(keep[..., None], vn, fn[:, None, :])
    pos = mesh.vertices[faces]  # (f, 3, 3)
    lo, hi = mesh.bounds
    centre = (lo + hi) / 2.0
    span = max(float(np.max(hi[:2] - lo[:2])), 1e-6)
    height = max(float(hi[2] - lo[2]), 1e-6)
    u = np.arctan2(pos[..., 1] - centre[1], pos[..., 0] - centre[0]) / (2 * math.pi) + 0.5
    wrap = (u.max(axis=1) - u.min(axis=1)) > 0.5
    u = np.where(wrap[:, None] & (u < 0.5), u + 1.0, u)
    v = (pos[..., 2] - lo[2]) / height
    uv_side = np.stack([u, v], axis=-1)
    uv_cap = np.stack([(pos[..., 0] - lo[0]) / span, (pos[..., 1] - lo[1]) / span], axis=-1)
    is_cap = np.abs(fn[:, 2]) > CAP_NZ
    out = {}
    for part, sel, uv in (("side", ~is_cap, uv_side), ("cap", is_cap, uv_cap)):
        if np.any(sel):
            out[part] = {"positions": pos[sel].reshape(-1, 3), "normals": normals[sel].reshape(-1, 3),
                         "uv": uv[sel].reshape(-1, 2)}
    return out
