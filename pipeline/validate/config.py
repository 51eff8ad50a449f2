"""The validation stage's options (``[pipeline.validate]``)."""
from __future__ import annotations

from dataclasses import dataclass

from pipeline.stage import StageConfig, option


@dataclass
class ValidateConfig(StageConfig):
    """Settings of the validation stage."""

    reference_frame: str = option("rig", "Frame of the reference mesh: 'rig' (truth/mesh.ply) or 'product'.",
                                  choices=("rig", "product"))
    colour_max_mm: float = option(2.0, "Distance shown at the top of the deviation colour scale, mm.", min=0.01)
