"""The modeling stage on a job folder: ``job/measure/`` (and ``job/views/``) in, ``job/model/`` out."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from pipeline.errors import StageInputError
from pipeline.model.build import model_with_fallbacks
from pipeline.model.config import ModelConfig
from pipeline.model.glb import lod_meshes, write_glb
from pipeline.stage import open_stage, read_stage, write_json

STAGE = "model"


def _other_candidates(job_dir: Path, chosen: str | None) -> list[dict[str, Any]]:
    """The measure stage's other measured candidates (``measure/candidates.json``), best first."""
    try:
        docs = json.loads((job_dir / "measure" / "candidates.json").read_text())
    except (OSError, ValueError):
        return []
    return [d for d in docs if isinstance(d, dict) and d.get("archetype") not in (None, chosen) and "parameters" in d]


def _model_pose(views_json: Path, doc: dict[str, Any]) -> np.ndarray:
    """The model's pose in the rig (4x4, product to rig frame): the views' product frame
    (identity where ``views_json`` is missing) moved by the measured offset of the silhouettes'
    centre lines, so that the model stands on the silhouettes' axis."""
    pose = np.eye(4)
    if views_json.is_file():
        pose = np.asarray(json.loads(views_json.read_text()).get("pose_in_rig", np.eye(4).tolist()), float)
    off = doc.get("silhouette", {}).get("centre_offset_mm", [0.0, 0.0])
    shift = np.eye(4)
    shift[:2, 3] = off
    return pose @ shift


def _write_lods(mesh: trimesh.Trimesh, budgets, out_dir: Path, meta: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The level-of-detail GLBs ``model_lod<N>.glb`` written to ``out_dir``; their records by budget."""
    lods = {}
    for n, m in lod_meshes(mesh, budgets).items():
        name = f"model_lod{n}.glb"
        size = write_glb(m, out_dir / name, meta)
        lods[str(n)] = {"path": name, "triangles": int(len(m.faces)), "bytes": size}
    return lods


def build_model(job_dir: Path, config: ModelConfig | None = None,
                parameters: dict[str, float] | None = None) -> dict[str, Any]:
    """Run the modeling stage on ``job_dir/measure`` (and the pose from ``job_dir/views``);
    writes ``job_dir/model``. Returns the model.json document.

    ``parameters`` (name -> value; an operator's, checked by the caller against the measured
    archetype's parameters) replace the measured values of those names: the model is then built
    from the parameters, never from the revolved profile (which would ignore them), and the
    measure stage's other candidates are not tried (the values are the measured archetype's).
    They are recorded in the stage's ``inputs``, as ``results.operator_parameters`` and, their
    names, as model.json's ``overridden``."""
    cfg = config or ModelConfig()
    job_dir = Path(job_dir)
    read_stage(job_dir, "measure")
    mpath = job_dir / "measure" / "measurements.json"
    if not mpath.is_file():
        raise StageInputError(f"{mpath} is missing: the measure stage did not write it")
    doc = json.loads(mpath.read_text())
    given = {k: float(v) for k, v in (parameters or {}).items()}
    if given:
        doc["parameters"] = {**doc.get("parameters", {}), **given}
        doc.pop("profile", None)          # a revolved profile would ignore the parameters
    vj = job_dir / "views" / "views.json"
    pose = _model_pose(vj, doc)
    inputs: dict[str, Any] = {"measurements": str(mpath), "views": str(vj)}
    if given:
        inputs["parameters"] = given
    with open_stage(job_dir, STAGE, inputs=inputs, config=cfg) as st:
        with st.timed("build"):
            others = [] if given else _other_candidates(job_dir, doc.get("archetype"))
            model, notes, built = model_with_fallbacks(doc, others, cfg.step)
            mesh = model.mesh
        if built is not doc:
            st.results.update({"archetype": built["archetype"], "rotational": bool(model.rotational),
                               "parameters": built["parameters"], "needs_review": True})
            doc = built
        for n in notes:
            st.warn(n)
        formats = ("step", "glb", "obj", "stl") if cfg.step else ("glb", "obj", "stl")
        with st.timed("export"):
            paths = model.export(st.dir, formats)
        with st.timed("lod"):
            lods = _write_lods(mesh, cfg.lods, st.dir, {"archetype": doc["archetype"], "parameters": model.params})
        qm = model.quad_mesh
        out = {
            "archetype": doc["archetype"], "rotational": bool(model.rotational), "parameters": model.params,
            "pose_in_rig": pose.tolist(), "frame": "product (mm, Z up, base on z = 0); glb: metres, Y up",
            "outputs": {k: p.name for k, p in paths.items()}, "lods": lods,
            "mesh": {"triangles": int(len(mesh.faces)), "quads": int(qm.n_quads), "vertices": int(len(mesh.vertices)),
                     "bytes": int((st.dir / "model.glb").stat().st_size), "watertight": bool(mesh.is_watertight)},
            "warnings": list(st.warnings),
        }
        if given:
            out["overridden"] = sorted(given)     # the parameters built from the given values
        write_json(st.dir / "model.json", out)
        st.outputs.update({k: p.name for k, p in paths.items()})
        st.outputs["model"] = "model.json"
        st.results.update({"pose_in_rig": pose.tolist(), "mesh": out["mesh"], "lods": lods})
        if given:
            st.results["operator_parameters"] = given
    return out
