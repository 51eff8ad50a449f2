"""The visual hull of calibrated silhouettes: carved over the plate, its roof over a flat top
cut, and meshed (`pipeline.reconstruct.hull` for the field, `pipeline.reconstruct.planes`
for the roof)."""
from __future__ import annotations

import numpy as np
import trimesh

from pipeline.errors import ReconstructionError
from pipeline.reconstruct.capture import View
from pipeline.reconstruct.config import ReconstructConfig
from pipeline.reconstruct.hull import FieldGrid, SilhouetteField, carve_field, mesh_field
from pipeline.reconstruct.planes import clip_above, clip_loss_mm, find_top_plane, silhouette_top


def carve_hull(views: list[View], masks: list[np.ndarray], plate_diameter: float, cfg: ReconstructConfig,
               coverage: list | None = None) -> FieldGrid:
    """The visual-hull field of calibrated silhouettes over the plate (`carve_field`);
    ``coverage``: per view the `BoundaryCoverage` of its mask or None."""
    misses = cfg.tolerated_misses if cfg.tolerated_misses >= 0 else 0
    field_ = SilhouetteField.from_masks(views, masks, misses=misses, coverage=coverage)
    r = plate_diameter / 2
    bounds = (np.array([-r, -r, 0.0]), np.array([r, r, cfg.max_height_mm]))
    return carve_field(field_, bounds, cfg.voxel_mm, cfg.coarse_mm)


def mesh_hull(grid: FieldGrid, cfg: ReconstructConfig) -> trimesh.Trimesh:
    """The watertight mesh of a carved field; `ReconstructionError` when it holds no product."""
    mesh = mesh_field(grid, keep_largest=cfg.keep_largest)
    if len(mesh.faces) == 0 or mesh.volume <= (4 * cfg.voxel_mm) ** 3:
        raise ReconstructionError("no product: the carved hull is empty or smaller than a few voxels, the views do not agree on a product")
    return mesh


def clip_roof(grid: FieldGrid, views: list[View], images: dict[str, np.ndarray], cfg: ReconstructConfig) -> tuple[FieldGrid, dict]:
    """``grid`` cut at the product's flat top when the images show one (`find_top_plane`)
    and no silhouette loses by it (`clip_loss_mm`); failing that (a top too plain for the views
    to agree on), at the lowest height the silhouettes allow (`silhouette_top`, with
    ``cfg.clip_silhouettes``); the report says what was done (``method``: images, silhouettes)."""
    top = find_top_plane(grid, views, images)
    rep = top.report()
    if top.found:
        loss = clip_loss_mm(grid, views, top.height_mm)
        rep["silhouette_loss_mm"] = round(loss, 3)
        if loss <= cfg.clip_max_loss_mm:
            rep["method"] = "images"
            return clip_above(grid, top.height_mm), rep
        rep.update(found=False, clipped_mm=0.0, reason=f"cutting at {top.height_mm:.2f} mm would take {loss:.2f} mm off a silhouette (at most {cfg.clip_max_loss_mm} mm)")
    if not cfg.clip_silhouettes:
        return grid, rep
    cut, loss = silhouette_top(grid, views)
    clipped = float(top.hull_top_mm) - cut
    if clipped <= 0:
        return grid, rep
    rep.update(found=True, method="silhouettes", height_mm=round(cut, 3), clipped_mm=round(clipped, 3),
               silhouette_loss_mm=round(loss, 3),
               reason=f"{rep['reason']}; cut where the silhouettes allow" if rep.get("reason") else "")
    return clip_above(grid, cut), rep


def reconstruct_from_masks(
    views: list[View], masks: list[np.ndarray], plate_diameter: float, cfg: ReconstructConfig
) -> tuple[trimesh.Trimesh, FieldGrid]:
    """Carve and mesh the visual hull of calibrated silhouettes (no files written, no roof
    cut: that needs the images, `clip_roof`)."""
    grid = carve_hull(views, masks, plate_diameter, cfg)
    return mesh_hull(grid, cfg), grid
