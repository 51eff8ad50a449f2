"""The model's GLB files: glTF binaries (metres, Y up) and their level-of-detail copies."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from catalog.model import GLTF_FROM_PRODUCT  # glTF: metres, Y up


def lod_meshes(mesh: trimesh.Trimesh, budgets) -> dict[int, trimesh.Trimesh]:
    """Decimated copies of ``mesh`` with at most each budget of triangles (libigl)."""
    import igl  # the decimation library, loaded only when level-of-detail meshes are made

    out = {}
    V = np.asarray(mesh.vertices, float)
    Fc = np.asarray(mesh.faces, np.int64)
    for n in sorted(budgets, reverse=True):
        if len(Fc) <= n:
            out[n] = mesh.copy()
            continue
        r = igl.decimate(V, Fc, int(n))
        U, G = (r[1], r[2]) if isinstance(r[0], (bool, np.bool_)) else (r[0], r[1])
        out[n] = trimesh.Trimesh(np.asarray(U), np.asarray(G), process=True)
    return out


def write_glb(mesh: trimesh.Trimesh, path: Path, metadata: dict | None = None) -> int:
    """Write a product-frame mesh (mm, Z up) to ``path`` as a GLB (metres, Y up), with
    ``metadata`` as its extras; returns the file's size in bytes."""
    g = mesh.copy()
    g.apply_transform(GLTF_FROM_PRODUCT)
    if metadata:
        g.metadata = dict(metadata)
    data = g.export(file_type="glb")
    Path(path).write_bytes(data)
    return len(data)
