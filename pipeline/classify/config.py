"""The classify stage's options (``[pipeline.classify]``)."""
from __future__ import annotations

from dataclasses import dataclass

from pipeline.classify import preprocess
from pipeline.stage import StageConfig, option


@dataclass
class ClassifyConfig(StageConfig):
    """Settings of the classifier cascade."""

    threshold: float = option(0.8, "Calibrated confidence below which a stage sends the product to review.",
                              min=0.0, max=1.0)
    review_levels: str = option("catalogable", "Which of the cascade's confidences send the product to review when under `threshold`: 'catalogable', the catalogable decision's alone (a catalogable product's first and second levels are weighed, with the fit of every candidate, by the measure stage's calibrated review: pipeline/measure/review.py), or 'all' (with the measure stage's review = 'rules').", choices=("catalogable", "all"))
    rotational_iou: float = option(0.95, "Overlap of the top and bottom silhouettes with a circle above which "
                                   "the product takes the rotational path.", min=0.5, max=1.0)
    rotational_spread: float = option(preprocess.ROTATIONAL_SPREAD, "Difference of the front and side silhouettes' widths "
                                      "(75th percentile over heights, in units of the larger width) up to which a product "
                                      "with circular top and bottom silhouettes takes the rotational path.", min=0.0, max=1.0)
    models_dir: str = option("", "Folder of the classifier models and MANIFEST.json (empty: the shipped models).")
    candidates: int = option(5, "Most likely archetypes listed as candidates (the measurement stage fits each and keeps the best; docs/classifier.md gives how often the truth is among them, `benchmarks/classify_verify.py` measures it).", min=1, max=40)
    family_candidates: bool = option(True, "Also list the most likely archetype of every macro family the first candidates leave out (a box taken for a bottle can still be fitted as a box).")
    neighbour_candidates: int = option(2, "Also list, for this many of the first candidates, the archetypes one first-level step away in the same family with the same second level (a bottle's profile count off by one, the cascade's commonest error).", min=0, max=10)
