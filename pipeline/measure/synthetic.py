"""Views of a product-frame mesh written as the views stage writes them (``views.json`` and
``silhouette_<name>.png``), for measuring a known mesh: a catalog product at known
parameters, a reference scan already in the product frame."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import trimesh

VIEW_NAMES = ("front", "right", "top", "front_right")


def write_views(mesh: trimesh.Trimesh, views_dir: Path, mm_per_px: float = 0.2, margin_mm: float = 2.0,
                names=VIEW_NAMES) -> Path:
    """Render ``names`` of ``mesh`` (mm, product frame) with the views stage's renderer into
    ``views_dir``; returns ``views_dir / 'views.json'``."""
    from pipeline.views import render_ortho

    views_dir = Path(views_dir)
    views_dir.mkdir(parents=True, exist_ok=True)
    entries = {}
    for name in names:
        ov = render_ortho(mesh, name, mm_per_px, margin_mm)
        sil = f"silhouette_{name}.png"
        cv2.imwrite(str(views_dir / sil), ov.silhouette.astype(np.uint8) * 255)
        e = ov.to_json()
        e["silhouette"] = sil
        entries[name] = e
    lo, hi = mesh.bounds
    doc = {"version": 1, "frame": "product", "units": "mm", "mm_per_px": mm_per_px,
           "pixel_convention": "origin_mm is the centre of pixel (0, 0); column along right, row along down",
           "pose_in_rig": np.eye(4).tolist(), "extents_mm": (hi - lo).tolist(), "views": entries}
    p = views_dir / "views.json"
    p.write_text(json.dumps(doc, indent=2))
    return p
