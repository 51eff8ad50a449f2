"""What the texture stage reads from a job folder: the model with its texture layout, the capture's
calibrated views with their product masks, and the rig's known lights.

The model is the model stage's: its quad mesh (``model/model.obj``, product frame, mm) placed in
the rig by ``model.json``'s ``pose_in_rig``. Its texture layout is the catalog's own where the
catalog gives one (`QuadMesh.to_trimesh_uv`, on the model rebuilt from ``model.json``, used only
when its vertices are those of ``model.obj``), else box-projection charts
(`pipeline.texture.atlas`).

The views are the capture's (``rig.json``), with the cameras the reconstruct stage recovered by
structure from motion where it did (``results.sfm``), limited to the views it carved with
(``results.views_used``); each with its product mask (``reconstruct/masks/<view>.png``) and its
relative exposure where ``capture.json`` records one.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh

from pipeline.errors import PipelineError, StageInputError
from pipeline.reconstruct.capture import Capture, View, load_capture
from pipeline.reconstruct.sfm_poses import views_from_report
from pipeline.texture.atlas import chart_atlas
from pipeline.texture.errors import TextureError
from pipeline.texture.views import BakeView, Lighting

#: A rebuilt model is the model stage's when its vertices lie this close to model.obj's, mm.
SAME_MODEL_MM = 1e-3


def read_json(path: Path, what: str) -> dict[str, Any]:
    """The JSON object in ``path``; `StageInputError` naming it and ``what`` wrote it otherwise."""
    if not path.is_file():
        raise StageInputError(f"{path} is missing: {what} did not write it")
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise StageInputError(f"{path} is not readable JSON: {exc}") from exc
    if not isinstance(doc, dict):
        raise StageInputError(f"{path}: expected a JSON object, got {type(doc).__name__}")
    return doc


def model_pose(doc: dict[str, Any], path: Path) -> np.ndarray:
    """``pose_in_rig`` of model.json as a 4 x 4 array; `StageInputError` where it is not one."""
    try:
        pose = np.asarray(doc["pose_in_rig"], float)
    except (KeyError, TypeError, ValueError) as exc:
        raise StageInputError(f"{path}: no pose_in_rig (a 4 x 4 matrix, product to rig frame)") from exc
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise StageInputError(f"{path}: pose_in_rig is {pose.shape}, expected a finite 4 x 4 matrix")
    return pose


def _rebuilt(doc: dict[str, Any], job_dir: Path):
    """The catalog model of model.json (archetype, parameters as built; a revolved profile from
    the measurements)."""
    import catalog

    params = doc.get("parameters") or {}
    if doc.get("rotational") and set(params) == {"profile_points", "height", "max_diameter"}:
        profile = read_json(job_dir / "measure" / "measurements.json", "the measure stage").get("profile")
        return catalog.revolve(np.asarray(profile, float))
    return catalog.get(doc["archetype"]).build(params, rotational=bool(doc.get("rotational")), free_sizes=True)


def _catalog_layout(doc: dict[str, Any], job_dir: Path, obj: trimesh.Trimesh):
    """(the model's mesh with the catalog's texture layout, why not where None, the catalog model)."""
    from catalog.mesh import QuadMesh

    if not hasattr(QuadMesh, "to_trimesh_uv"):
        return None, "the catalog gives no texture layout", None
    try:
        model = _rebuilt(doc, job_dir)
        qm = model.quad_mesh
    except (PipelineError, KeyError, TypeError, ValueError, ImportError) as exc:
        return None, f"the model could not be rebuilt from model.json ({exc})", None
    except Exception as exc:  # noqa: BLE001 - the catalog's own errors (CatalogError) and its libraries'
        return None, f"the model could not be rebuilt from model.json ({type(exc).__name__}: {exc})", None
    V = np.asarray(qm.vertices, float)
    if V.shape != obj.vertices.shape or np.max(np.abs(V - obj.vertices)) > SAME_MODEL_MM:
        return None, "the model rebuilt from model.json is not model.obj's", None
    return qm.to_trimesh_uv(), "", model


def model_surface(job_dir: Path, doc: dict[str, Any], atlas_size: int):
    """(the model in the product frame with ``visual.uv``, which layout it has: ``catalog`` or
    ``charts``, notes, the catalog model where the layout is the catalog's, else None) for the
    job's finished model stage."""
    path = job_dir / "model" / (doc.get("outputs") or {}).get("obj", "model.obj")
    if not path.is_file():
        raise StageInputError(f"{path} is missing: the model stage did not write the model's quad mesh")
    obj = trimesh.load(path, force="mesh", process=False)
    if not isinstance(obj, trimesh.Trimesh) or len(obj.faces) == 0:
        raise StageInputError(f"{path} holds no triangles, expected the model's quad mesh")
    mesh, why, model = _catalog_layout(doc, job_dir, obj)
    if mesh is not None:
        return mesh, "catalog", [], model
    plain = trimesh.Trimesh(obj.vertices, obj.faces, process=False)
    return chart_atlas(plain, atlas_size), "charts", [f"texture layout: box-projection charts ({why})"], None


def _exposures(capture_dir: Path) -> dict[str, float]:
    """View name -> relative exposure from capture.json (where it records one)."""
    try:
        doc = json.loads((capture_dir / "capture.json").read_text())
    except (OSError, ValueError):
        return {}
    out = {}
    for v in doc.get("views") or []:
        e = v.get("exposure_relative") if isinstance(v, dict) else None
        if isinstance(e, (int, float)) and not isinstance(e, bool) and np.isfinite(e) and e > 0:
            out[str(v.get("name"))] = float(e)
    return out


def _reader(view: View, mask_path: Path):
    """A function reading the view's image and its product mask, each checked against rig.json."""
    def read() -> tuple[np.ndarray, np.ndarray]:
        image = view.read_image()
        mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise StageInputError(f"mask {mask_path} is missing or unreadable: the reconstruct stage writes one "
                                  f"0/255 PNG per view")
        if mask.shape != (view.height, view.width):
            raise TextureError(f"mask {mask_path} is {mask.shape[1]}x{mask.shape[0]} px but view {view.name}'s camera "
                               f"in rig.json is {view.width}x{view.height} px: the mask does not match the capture")
        return image, mask > 127
    return read


def capture_views(job_dir: Path, capture_dir: Path, rec: dict[str, Any]) -> tuple[Capture, list[BakeView]]:
    """(the capture, the views to bake from) of the job (module docstring)."""
    cap = load_capture(capture_dir)
    res = rec.get("results") or {}
    views = list(cap.views)
    if res.get("mode") == "sfm" and isinstance(res.get("sfm"), dict) and res["sfm"].get("cameras"):
        views = views_from_report(cap, res["sfm"])
    used = res.get("views_used")
    if isinstance(used, list):
        views = [v for v in views if v.name in set(used)]
    masks = job_dir / "reconstruct" / (rec.get("outputs") or {}).get("masks", "masks")
    exposure = _exposures(capture_dir)
    out = []
    for v in views:
        mask_path = masks / f"{v.name}.png"
        if not mask_path.is_file():
            raise StageInputError(f"mask {mask_path} is missing: the reconstruct stage wrote no product mask for "
                                  f"view {v.name} of {capture_dir / 'rig.json'}")
        out.append(BakeView(v.name, v.K, v.dist, v.R, v.t, v.turntable_deg, _reader(v, mask_path),
                            exposure.get(v.name, 1.0)))
    if not out:
        raise StageInputError(f"no view of {capture_dir / 'rig.json'} is left to texture from (reconstruct's "
                              f"views_used: {used})")
    return cap, out


def rig_lighting(cap: Capture) -> tuple[Lighting | None, str]:
    """The rig's directional lights at the capture's levels (capture.json ``light_levels``), or
    None and why not: rig.json or capture.json does not describe them."""
    lights = cap.rig.lights if cap.rig is not None else None
    if not lights:
        return None, "rig.json lists no lights"
    try:
        doc = json.loads((cap.root / "capture.json").read_text())
        levels = {int(x["channel"]): float(x["level"]) for x in doc["light_levels"]}
    except (OSError, ValueError, KeyError, TypeError):
        return None, f"{cap.root / 'capture.json'} records no light_levels"
    dirs, rads = [], []
    for li in lights:
        if li.type != "directional":
            continue
        if li.pose is None or li.max_intensity is None:
            return None, f"rig.json's light {li.channel} '{li.name}' has no pose or max_intensity"
        colour = np.asarray(li.color if li.color is not None else (1.0, 1.0, 1.0), float)
        dirs.append(np.asarray(li.pose, float)[:3, 2])
        rads.append(levels.get(li.channel, 0.0) * float(li.max_intensity) * colour)
    if not dirs:
        return None, "rig.json lists no directional light"
    axis = np.asarray(cap.rig.turntable.axis, float)
    return Lighting(np.array(dirs), np.array(rads), axis), ""
