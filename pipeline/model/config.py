"""The modeling stage's options (``[pipeline.model]``)."""
from __future__ import annotations

from dataclasses import dataclass

from pipeline.errors import StageConfigError
from pipeline.stage import StageConfig, option


@dataclass
class ModelConfig(StageConfig):
    """Settings of the modeling stage."""

    lods: tuple = option((5000, 2000, 500), "Triangle budgets of the level-of-detail GLBs (whole numbers of at least 12, at most 8 of them).")
    step: bool = option(True, "Also write model.step (needs the CAD kernel: a few seconds).")

    def validate(self) -> None:
        super().validate()
        lods = self.lods
        if (not isinstance(lods, (tuple, list)) or len(lods) > 8
                or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 12 for n in lods)):
            raise StageConfigError(f"ModelConfig.lods = {lods!r}: expected at most 8 whole triangle budgets of at least 12")
