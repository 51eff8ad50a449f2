"""The views stage's options (``[pipeline.views]``)."""
from __future__ import annotations

from dataclasses import dataclass

from pipeline.stage import StageConfig, option


@dataclass
class ViewsConfig(StageConfig):
    """Settings of the orthographic views."""

    mm_per_px: float = option(0.2, "Scale of every orthographic view, mm per pixel.", min=0.01, max=10.0)
    margin_mm: float = option(2.0, "Empty border around the product in every view, mm.", min=0.0, max=100.0)
    color: bool = option(True, "Also write colour orthophotos projected from the capture images.")
