"""The validation stage: how far the generated model is from a reference (paper, section 4).

    from pipeline.validate import validate
    result = validate(Path("job"), Path("capture/truth/mesh.ply"))   # writes job/validate/

The paper's measure: the distance of every reference-mesh vertex to the generated surface
(libigl `point_mesh_squared_distance`), as median, mean, 95th percentile and maximum, mm.
The reference is taken in the rig frame when it comes from ``truth/`` (``reference_frame='rig'``,
brought into the product frame with the inverse of ``pose_in_rig``) or already in the product
frame (``'product'``).

Outputs under ``job/validate/``: ``validation.json`` (the figures), ``deviation.png`` (the
reference's vertices coloured by their distance, front and side, like the paper's Figure 13),
``overlay.png`` (the measured half-profiles and the model's silhouette over the front and
side silhouettes, like Figure 8), ``stage.json``.

The package's modules (this module re-exports their public names):

  `pipeline.validate.config`    `ValidateConfig`, the stage's options;
  `pipeline.validate.errors`    `ValidationError`;
  `pipeline.validate.distance`  `deviation`: the distances and their figures;
  `pipeline.validate.images`    `deviation_image`, `overlay_image`;
  `pipeline.validate.stage`     `validate`: the stage on a job folder and its files.
"""
from __future__ import annotations

from pipeline.validate.config import ValidateConfig
from pipeline.validate.distance import deviation
from pipeline.validate.errors import ValidationError
from pipeline.validate.images import deviation_image, overlay_image
from pipeline.validate.stage import STAGE, validate

__all__ = ["ValidateConfig", "ValidationError", "validate", "deviation", "deviation_image", "overlay_image", "STAGE"]
