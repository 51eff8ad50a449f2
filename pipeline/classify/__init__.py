"""The classify stage: the CNN cascade that assigns an archetype code (paper, section 3.3).

    from pipeline.classify import ClassifyConfig, classify
    classify(Path("job"))        # reads job/views/, writes job/classify/

Outputs under ``job/classify/``: ``classification.json`` (catalogable, archetype, rotational,
per-stage confidence, needs_review, the candidates (the `candidates` most likely, the likeliest of
every other macro family and the profile-count neighbours), the probabilities of
every stage and the symmetry measures) and ``stage.json``.

The cascade runs with onnxruntime on the models shipped in ``pipeline/classify/models``
(``MANIFEST.json`` records their training seed, sizes, accuracy and sha256; a model whose
checksum does not match is refused). Training (``station train``, the ``training`` package, which
imports this one and is imported by nothing of the runtime) needs the ``train`` extra.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.classify import preprocess, section
from pipeline.classify.errors import ClassifyError, ModelChecksumError, ModelError, ViewsInputError
from pipeline.classify.runtime import MODELS_DIR, Cascade, Classification, load_manifest
from pipeline.stage import StageConfig, open_stage, option, read_stage, write_json

__all__ = ["ClassifyConfig", "classify", "classify_silhouettes", "read_silhouettes", "views_scale", "Cascade", "Classification",
           "load_manifest", "ClassifyError", "ModelError", "ModelChecksumError", "ViewsInputError", "MODELS_DIR"]

STAGE = "classify"
_CACHE: dict[tuple, Cascade] = {}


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


def cascade_for(cfg: ClassifyConfig) -> Cascade:
    d = str(Path(cfg.models_dir) if cfg.models_dir else MODELS_DIR)
    key = (d, cfg.threshold, cfg.rotational_iou, cfg.rotational_spread, cfg.candidates, cfg.family_candidates,
           cfg.neighbour_candidates)
    if key not in _CACHE:
        _CACHE[key] = Cascade.load(Path(d), threshold=cfg.threshold, rotational_iou=cfg.rotational_iou,
                                   rotational_spread=cfg.rotational_spread,
                                   candidates=cfg.candidates, family_candidates=cfg.family_candidates,
                                   neighbour_candidates=cfg.neighbour_candidates)
    return _CACHE[key]


def read_silhouettes(views_dir: Path, names: tuple[str, ...] = ("front", "right", "top", "bottom")) -> dict[str, np.ndarray]:
    """The views stage's silhouettes as bool arrays; `ViewsInputError` naming a missing or empty one."""
    views_dir = Path(views_dir)
    doc_path = views_dir / "views.json"
    entries: dict[str, Any] = {}
    if doc_path.is_file():
        try:
            entries = json.loads(doc_path.read_text()).get("views", {})
        except ValueError as exc:
            raise ViewsInputError(f"{doc_path} is not readable JSON: {exc}") from exc
    out = {}
    for n in names:
        f = views_dir / entries.get(n, {}).get("silhouette", f"silhouette_{n}.png")
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) if f.is_file() else None
        if img is None:
            raise ViewsInputError(f"silhouette {f} is missing or unreadable (expected a 0/255 PNG from the views stage)")
        sil = img > 127
        if not sil.any():
            raise ViewsInputError(f"silhouette {f} is empty: the {n} view shows no product")
        out[n] = sil
    return out


def views_scale(views_dir: Path, name: str) -> float:
    """mm per pixel of view `name` in the views stage's views.json (its default where none is recorded)."""
    doc_path = Path(views_dir) / "views.json"
    if not doc_path.is_file():
        return section.MM_PER_PX
    try:
        v = json.loads(doc_path.read_text()).get("views", {}).get(name, {}).get("mm_per_px", section.MM_PER_PX)
        scale = float(v)
    except (ValueError, TypeError, AttributeError) as exc:
        raise ViewsInputError(f"{doc_path}: the {name} view's mm_per_px is not a number: {exc}") from exc
    if not scale > 0:
        raise ViewsInputError(f"{doc_path}: the {name} view's mm_per_px is {scale}, expected a positive scale")
    return scale


def classify_silhouettes(sils: dict[str, np.ndarray], config: ClassifyConfig | None = None,
                         mm_per_px: float = section.MM_PER_PX) -> Classification:
    """The cascade on one product's silhouettes of `mm_per_px` (the scale the section cue reads the
    top view at)."""
    cfg = config or ClassifyConfig()
    cfg.validate()
    return cascade_for(cfg).classify(sils, mm_per_px)


def classify(job_dir: Path, config: ClassifyConfig | None = None) -> dict[str, Any]:
    """Run the classify stage on ``job_dir`` (which holds a finished ``views``); writes ``job_dir/classify``."""
    cfg = config or ClassifyConfig()
    job_dir = Path(job_dir)
    read_stage(job_dir, "views")
    views_dir = job_dir / "views"
    with open_stage(job_dir, STAGE, inputs={"views": str(views_dir)}, config=cfg) as st:
        with st.timed("load_models"):
            cascade = cascade_for(cfg)
        with st.timed("read"):
            sils = read_silhouettes(views_dir)
            scale = views_scale(views_dir, "top")
        with st.timed("cascade"):
            res = cascade.classify(sils, scale)
        doc = res.to_json()
        doc["models"] = {"manifest": str(cascade.dir / "MANIFEST.json"),
                         "sha256": {k: v["sha256"] for k, v in cascade.manifest["files"].items()}}
        doc["unsure"] = [k for k, v in res.confidence.items() if v < cfg.threshold]
        if cfg.review_levels == "catalogable" and res.catalogable:
            doc["needs_review"] = "catalogable" in doc["unsure"]
        write_json(st.dir / "classification.json", doc)
        listed = ", ".join(f"{c['archetype'] or 'not catalogable'} ({c['p']:.2f})" for c in res.candidates)
        if doc["needs_review"]:
            st.warn(f"confidence below {cfg.threshold} ({res.confidence}): needs review; candidates {listed}")
        elif doc["unsure"]:
            st.warn(f"confidence of the {' and '.join(doc['unsure'])} below {cfg.threshold} ({res.confidence}): "
                    f"the measure stage's review weighs it with the candidates' fits; candidates {listed}")
        st.outputs["classification"] = "classification.json"
        st.results.update({k: doc[k] for k in ("catalogable", "archetype", "rotational", "confidence", "needs_review")})
    return {"dir": str(job_dir / STAGE), **doc, "warnings": st.warnings, "timings_s": st.timings}
