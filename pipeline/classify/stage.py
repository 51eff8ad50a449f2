"""The classify stage on a job folder: ``job/views/`` in, ``job/classify/`` out."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline.classify.cascades import cascade_for
from pipeline.classify.config import ClassifyConfig
from pipeline.classify.silhouettes import read_silhouettes, views_scale
from pipeline.stage import open_stage, read_stage, write_json

STAGE = "classify"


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
