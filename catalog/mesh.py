"""Quad-dominant polygon meshes: the real-time output of an archetype (OBJ with quads;
triangulated for GLB and STL)."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np


class QuadMesh:
    """Vertices (n, 3) float mm and faces as lists of 3 or 4 vertex indices, outward oriented."""

    def __init__(self, vertices: np.ndarray, faces: Sequence[Sequence[int]]):
        self.vertices = np.asarray(vertices, dtype=float)
        self.faces = [list(map(int, f)) for f in faces]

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
        tris = []
        for f in self.faces:
            if len(f) == 3:
                tris.append(f)
            else:
                a, b, c, d = f
                tris.append([a, b, c])
                tris.append([a, c, d])
        return np.asarray(tris, dtype=np.int64)

    def to_trimesh(self, metadata: dict | None = None):
        import trimesh

        tm = trimesh.Trimesh(self.vertices, self.triangles(), process=False)
        tm.merge_vertices(digits_vertex=6)
        tm.remove_unreferenced_vertices()
        if metadata:
            tm.metadata.update(metadata)
        return tm

    def write_obj(self, path: Path, header: str = "") -> None:
        """Wavefront OBJ in mm, Z up, with quads kept as quads."""
        lines = [f"# {line}" for line in header.splitlines()] if header else []
        lines += [f"v {x:.5f} {y:.5f} {z:.5f}" for x, y, z in self.vertices]
        lines += ["f " + " ".join(str(i + 1) for i in f) for f in self.faces]
        Path(path).write_text("\n".join(lines) + "\n")
