"""The validation stage on a job folder: ``job/model/`` and a reference mesh in, ``job/validate/`` out."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from pipeline.errors import StageInputError
from pipeline.stage import open_stage, read_stage, write_json
from pipeline.validate.config import ValidateConfig
from pipeline.validate.distance import deviation
from pipeline.validate.errors import ValidationError
from pipeline.validate.images import deviation_image, overlay_image

STAGE = "validate"


def validate(job_dir: Path, reference_mesh_path: Path, config: ValidateConfig | None = None) -> dict[str, Any]:
    """Compare ``job_dir/model/model.stl`` with the reference mesh; writes ``job_dir/validate``."""
    cfg = config or ValidateConfig()
    job_dir = Path(job_dir)
    reference_mesh_path = Path(reference_mesh_path)
    read_stage(job_dir, "model")
    model_path = job_dir / "model" / "model.stl"
    if not model_path.is_file():
        raise StageInputError(f"{model_path} is missing: the model stage did not write it")
    if not reference_mesh_path.is_file():
        raise ValidationError(f"reference mesh {reference_mesh_path} does not exist")
    with open_stage(job_dir, STAGE, inputs={"model": str(model_path), "reference": str(reference_mesh_path)}, config=cfg) as st:
        ref = trimesh.load(reference_mesh_path, force="mesh", process=False)
        if not isinstance(ref, trimesh.Trimesh) or len(ref.vertices) == 0:
            raise ValidationError(f"reference mesh {reference_mesh_path} holds no vertices")
        model = trimesh.load(model_path, force="mesh")
        if cfg.reference_frame == "rig":
            mj = json.loads((job_dir / "model" / "model.json").read_text())
            pose = np.asarray(mj.get("pose_in_rig", np.eye(4).tolist()), float)
            ref = ref.copy()
            ref.apply_transform(np.linalg.inv(pose))
        with st.timed("distance"):
            d, stats = deviation(ref, model)
        with st.timed("images"):
            deviation_image(ref, d, st.dir / "deviation.png", cfg.colour_max_mm,
                            f"median {stats['median_mm']:.2f} mm, mean {stats['mean_mm']:.2f} mm, p95 {stats['p95_mm']:.2f} mm")
            has_overlay = overlay_image(job_dir, model, st.dir / "overlay.png")
        doc = {"reference": str(reference_mesh_path), "reference_frame": cfg.reference_frame, **stats,
               "outputs": {"deviation": "deviation.png", **({"overlay": "overlay.png"} if has_overlay else {})}}
        write_json(st.dir / "validation.json", doc)
        st.outputs.update(doc["outputs"])
        st.outputs["validation"] = "validation.json"
        st.results.update(stats)
    return doc
