"""The views stage: the reconstruction in the product frame and its six metric orthographic
views, plus one diagonal view (``front_right``, looking at the front-right vertical edge) that
measures a section's shape between its axes (a linear bottle's squareness).

    from pipeline.views import ViewsConfig, make_views
    make_views(Path("job"))          # reads job/reconstruct/, writes job/views/

Outputs under ``job/views/``:
  ``silhouette_<name>.png``  0/255 binary silhouettes (classifier, measurements);
  ``color_<name>.png``       colour orthophotos projected from the camera images (dashboard);
  ``mesh.ply``               the reconstruction in the product frame, mm;
  ``views.json``             scale, and for every view its pixel axes and the product-frame
                             position (mm) of the centre of pixel (0, 0);
  ``stage.json``.

A product-frame point P appears in view ``v`` at column ``(P - origin_mm) . right / mm_per_px``
and row ``(P - origin_mm) . down / mm_per_px``.

The package's modules (this module re-exports their public names):

  `pipeline.views.config`  `ViewsConfig`, the stage's options;
  `pipeline.views.ortho`   the view axes (`VIEW_AXES`, `SIX_VIEWS`), `OrthoView`, `render_ortho` and
                           the comparison of silhouettes (`silhouette_iou`, `boundary_error_px`,
                           `shift_to_grid`);
  `pipeline.views.colour`  the colour orthophotos (`colour_orthophoto`, `best_capture_view`);
  `pipeline.views.orient`  the product frame (`product_pose`);
  `pipeline.views.raster`  the triangle rasteriser;
  `pipeline.views.stage`   `make_views`: the stage on a job folder and its files.
"""
from __future__ import annotations

from pipeline.views.colour import best_capture_view, colour_orthophoto
from pipeline.views.config import ViewsConfig
from pipeline.views.ortho import (SIX_VIEWS, VIEW_AXES, OrthoView, boundary_error_px, render_ortho, shift_to_grid,
                                  silhouette_iou)
from pipeline.views.orient import product_pose
from pipeline.views.raster import rasterize
from pipeline.views.stage import STAGE, make_views

__all__ = ["ViewsConfig", "make_views", "OrthoView", "render_ortho", "VIEW_AXES", "SIX_VIEWS", "silhouette_iou",
           "boundary_error_px", "shift_to_grid", "best_capture_view", "colour_orthophoto", "product_pose", "rasterize",
           "STAGE"]
