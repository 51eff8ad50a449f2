"""The cascade a classify config asks for, loaded once per process, and the cascade on one
product's silhouettes."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.classify import section
from pipeline.classify.config import ClassifyConfig
from pipeline.classify.runtime import MODELS_DIR, Cascade, Classification

_CACHE: dict[tuple, Cascade] = {}


def cascade_for(cfg: ClassifyConfig) -> Cascade:
    """The cascade of ``cfg``'s models and settings, loaded (checksums verified) once per process."""
    d = str(Path(cfg.models_dir) if cfg.models_dir else MODELS_DIR)
    key = (d, cfg.threshold, cfg.rotational_iou, cfg.rotational_spread, cfg.candidates, cfg.family_candidates,
           cfg.neighbour_candidates)
    if key not in _CACHE:
        _CACHE[key] = Cascade.load(Path(d), threshold=cfg.threshold, rotational_iou=cfg.rotational_iou,
                                   rotational_spread=cfg.rotational_spread,
                                   candidates=cfg.candidates, family_candidates=cfg.family_candidates,
                                   neighbour_candidates=cfg.neighbour_candidates)
    return _CACHE[key]


def classify_silhouettes(sils: dict[str, np.ndarray], config: ClassifyConfig | None = None,
                         mm_per_px: float = section.MM_PER_PX) -> Classification:
    """The cascade on one product's silhouettes of `mm_per_px` (the scale the section cue reads the
    top view at)."""
    cfg = config or ClassifyConfig()
    cfg.validate()
    return cascade_for(cfg).classify(sils, mm_per_px)
