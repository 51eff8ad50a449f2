"""The paper's measure of a model against a reference: the distance of every reference-mesh
vertex to the generated surface (libigl `point_mesh_squared_distance`)."""
from __future__ import annotations

import numpy as np
import trimesh

from pipeline.validate.errors import ValidationError


def deviation(reference: trimesh.Trimesh, model: trimesh.Trimesh) -> tuple[np.ndarray, dict[str, float]]:
    """Distances (mm) of every reference vertex to the model's surface, and their figures."""
    import igl  # the geometry library, loaded only when distances are measured

    P = np.ascontiguousarray(reference.vertices, dtype=float)
    V = np.ascontiguousarray(model.vertices, dtype=float)
    Fc = np.ascontiguousarray(model.faces, dtype=np.int64)
    if len(P) == 0 or len(Fc) == 0:
        raise ValidationError("cannot compare an empty mesh: the reference or the model has no vertices/faces")
    d2 = igl.point_mesh_squared_distance(P, V, Fc)[0]
    d = np.sqrt(np.maximum(d2, 0.0))
    stats = {"median_mm": float(np.median(d)), "mean_mm": float(d.mean()), "p95_mm": float(np.percentile(d, 95)),
             "max_mm": float(d.max()), "vertices": int(len(d))}
    return d, stats
