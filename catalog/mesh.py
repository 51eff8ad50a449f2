"""Quad-dominant polygon meshes: the real-time output of an archetype (OBJ with quads;
triangulated for GLB and STL), optionally with a UV layout for a texture (`catalog.uv`)."""
from __future__ import annotations

from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np

from catalog.errors import BuildError

# The material an OBJ with UVs names (`usemtl`) for its texture, in the library `mtl`.
OBJ_MATERIAL = "label"


class UVLayout(NamedTuple):
    """Texture coordinates of a mesh (see `QuadMesh`)."""

    uvs: np.ndarray
    face_uvs: list[list[int]]
    islands: list[dict]


class QuadMesh:
    """Vertices (n, 3) float mm and faces as lists of 3 or 4 vertex indices, outward oriented.

    With a UV layout (given, or computed on first use from `layout`):
    uvs : (k, 2) float in [0, 1] (OBJ convention: origin bottom left, v up).
    face_uvs : parallel to `faces`, indices into `uvs` (the same count as each face's vertices).
    islands : dicts with 'name' ('side', 'top', 'bottom', 'front', 'back', ...), 'rect'
        (u0, v0, u1, v1) and 'faces' (face indices), and how the island maps ('mapping').
    seams : (vertex, vertex) pairs: the edges where the UVs of the faces on either side differ.
    Without one, all four are None.
    """

    def __init__(self, vertices: np.ndarray, faces: Sequence[Sequence[int]], uvs: np.ndarray | None = None,
                 face_uvs: Sequence[Sequence[int]] | None = None, islands: list[dict] | None = None,
                 layout: Callable[[], UVLayout] | None = None):
        self.vertices = np.asarray(vertices, dtype=float)
        self.faces = [list(map(int, f)) for f in faces]
        self._layout = layout
        self._uv: UVLayout | None = None
        self._seams: list[tuple[int, int]] | None = None
        if uvs is not None or face_uvs is not None:
            self.set_uvs(UVLayout(uvs, face_uvs, islands or []))

    def set_uvs(self, layout: UVLayout) -> "QuadMesh":
        """Give the mesh this UV layout (checked: one UV index per face corner, UVs in
        [0, 1]); returns the mesh."""
        if layout.uvs is None or layout.face_uvs is None:
            raise BuildError("a mesh's UV layout needs both 'uvs' and 'face_uvs'")
        uvs = np.asarray(layout.uvs, dtype=float)
        face_uvs = [list(map(int, f)) for f in layout.face_uvs]
        if uvs.ndim != 2 or uvs.shape[1] != 2 or not np.all(np.isfinite(uvs)):
            raise BuildError(f"mesh 'uvs' must be a finite (k, 2) array, got shape {uvs.shape}")
        if len(uvs) and (uvs.min() < 0.0 or uvs.max() > 1.0):
            raise BuildError(f"mesh 'uvs' must lie in [0, 1], got {uvs.min():.4g}..{uvs.max():.4g}")
        if len(face_uvs) != len(self.faces):
            raise BuildError(f"mesh 'face_uvs' must have one entry per face ({len(self.faces)}), got {len(face_uvs)}")
        for i, (f, t) in enumerate(zip(self.faces, face_uvs)):
            if len(f) != len(t):
                raise BuildError(f"face {i} has {len(f)} vertices but {len(t)} UV indices")
            if min(t) < 0 or max(t) >= len(uvs):
                raise BuildError(f"face {i} has UV indices outside 0..{len(uvs) - 1}: {t}")
        self._uv = UVLayout(uvs, face_uvs, list(layout.islands))
        self._seams = None
        self._layout = None
        return self

    def defer_uvs(self, layout: Callable[[], UVLayout]) -> "QuadMesh":
        """Give the mesh the UV layout that `layout()` makes, on first use; returns the mesh."""
        self._uv, self._seams, self._layout = None, None, layout
        return self

    def _uv_layout(self) -> UVLayout | None:
        if self._uv is None and self._layout is not None:
            self.set_uvs(self._layout())
        return self._uv

    @property
    def has_uvs(self) -> bool:
        return self._uv_layout() is not None

    @property
    def uvs(self) -> np.ndarray | None:
        uv = self._uv_layout()
        return None if uv is None else uv.uvs

    @property
    def face_uvs(self) -> list[list[int]] | None:
        uv = self._uv_layout()
        return None if uv is None else uv.face_uvs

    @property
    def islands(self) -> list[dict] | None:
        uv = self._uv_layout()
        return None if uv is None else uv.islands

    @property
    def seams(self) -> list[tuple[int, int]] | None:
        uv = self._uv_layout()
        if uv is None:
            return None
        if self._seams is None:
            self._seams = _seam_edges(self.faces, uv.face_uvs)
        return self._seams

    def untextured(self) -> "QuadMesh":
        """The same vertices and faces without a UV layout."""
        return QuadMesh(self.vertices, self.faces)

    @property
    def n_quads(self) -> int:
        return sum(1 for f in self.faces if len(f) == 4)

    @property
    def n_triangles_faces(self) -> int:
        return sum(1 for f in self.faces if len(f) == 3)

    @property
    def quad_ratio(self) -> float:
        return self.n_quads / max(1, len(self.faces))

    def triangles(self) -> np.ndarray:
        """(t, 3) int: each quad split along its first diagonal."""
        return _split(self.faces)

    def uv_triangles(self) -> np.ndarray:
        """(t, 3) int: UV indices of `triangles()`, corner by corner (a mesh with UVs)."""
        uv = self._uv_layout()
        if uv is None:
            raise BuildError("this mesh has no UV layout")
        return _split(uv.face_uvs)

    def triangle_faces(self) -> np.ndarray:
        """(t,) int: the face each of `triangles()` comes from."""
        return np.repeat(np.arange(len(self.faces)), [1 if len(f) == 3 else 2 for f in self.faces])

    def to_trimesh(self, metadata: dict | None = None):
        import trimesh

        tm = trimesh.Trimesh(self.vertices, self.triangles(), process=False)
        tm.merge_vertices(digits_vertex=6)
        tm.remove_unreferenced_vertices()
        if metadata:
            tm.metadata.update(metadata)
        return tm

    def to_trimesh_uv(self, metadata: dict | None = None):
        """A `trimesh.Trimesh` with texture coordinates: one vertex per UV (vertices split
        at UV seams), triangulated like `triangles()`, `visual` a `TextureVisuals(uv=...)`
        (no image: the baker adds it), and `metadata['face_quad']`: each triangle's face."""
        import trimesh

        uv = self._uv_layout()
        if uv is None:
            raise BuildError("this mesh has no UV layout")
        owner = np.full(len(uv.uvs), -1, dtype=np.int64)
        for f, t in zip(self.faces, uv.face_uvs):
            owner[t] = f
        if np.any(owner < 0):
            raise BuildError("some mesh UVs belong to no face")
        tm = trimesh.Trimesh(self.vertices[owner], _split(uv.face_uvs), process=False,
                             visual=trimesh.visual.TextureVisuals(uv=uv.uvs.copy()))
        tm.metadata.update(metadata or {})
        tm.metadata["face_quad"] = self.triangle_faces()
        return tm

    def write_obj(self, path: Path, header: str = "", mtl: str | None = None) -> None:
        """Wavefront OBJ in mm, Z up, with quads kept as quads. With a UV layout also the
        texture coordinates (`vt`, faces as `v/vt`) and, where `mtl` names a material
        library file, `mtllib` and `usemtl` (material `OBJ_MATERIAL`)."""
        lines = [f"# {line}" for line in header.splitlines()] if header else []
        uv = self._uv_layout()
        if uv is not None and mtl:
            lines.append(f"mtllib {mtl}")
        lines += [f"v {x:.5f} {y:.5f} {z:.5f}" for x, y, z in self.vertices]
        if uv is None:
            lines += ["f " + " ".join(str(i + 1) for i in f) for f in self.faces]
        else:
            lines += [f"vt {u:.6f} {v:.6f}" for u, v in uv.uvs]
            if mtl:
                lines.append(f"usemtl {OBJ_MATERIAL}")
            lines += ["f " + " ".join(f"{i + 1}/{j + 1}" for i, j in zip(f, t)) for f, t in zip(self.faces, uv.face_uvs)]
        Path(path).write_text("\n".join(lines) + "\n")


def _split(faces: Sequence[Sequence[int]]) -> np.ndarray:
    """(t, 3) int: triangles and quads split along their first diagonal."""
    tris = []
    for f in faces:
        if len(f) == 3:
            tris.append(f)
        else:
            a, b, c, d = f
            tris.append([a, b, c])
            tris.append([a, c, d])
    return np.asarray(tris, dtype=np.int64)


def _seam_edges(faces: Sequence[Sequence[int]], face_uvs: Sequence[Sequence[int]]) -> list[tuple[int, int]]:
    """Edges (sorted vertex pairs) whose two faces give their ends different UVs."""
    seen: dict[tuple[int, int], tuple[int, int]] = {}
    seams = set()
    for f, t in zip(faces, face_uvs):
        for k in range(len(f)):
            a, b = f[k], f[(k + 1) % len(f)]
            ta, tb = t[k], t[(k + 1) % len(f)]
            key, val = ((a, b), (ta, tb)) if a < b else ((b, a), (tb, ta))
            if key in seen and seen[key] != val:
                seams.add(key)
            seen.setdefault(key, val)
    return sorted(seams)
