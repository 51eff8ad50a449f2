"""The validation stage: how far the generated model is from a reference (paper, section 4).

    from pipeline.validate import validate
    result = validate(Path("job"), Path("capture/truth/mesh.ply"))   # writes job/validate/

The paper's measure: the distance of every reference-mesh vertex to the generated surface
(libigl `point_mesh_squared_distance`), as median, mean, 95th percentile and maximum, mm.
The reference is taken in the rig frame when it comes from ``truth/`` (``reference_frame='rig'``,
brought into the product frame with the inverse of ``pose_in_rig``) or already in the product
frame (``'product'``).

Outputs under ``job/validate/``: ``validation.json`` (the figures), ``deviation.png`` (the
reference's vertices coloured by their distance, front and side, like the paper's Figure 13),
``overlay.png`` (the measured half-profiles and the model's silhouette over the front and
side silhouettes, like Figure 8), ``stage.json``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from pipeline.errors import PipelineError, StageInputError
from pipeline.stage import StageConfig, open_stage, option, read_stage, write_json

__all__ = ["ValidateConfig", "ValidationError", "validate", "deviation", "deviation_image", "overlay_image"]

STAGE = "validate"


class ValidationError(PipelineError):
    """The reference mesh or the model cannot be compared."""


@dataclass
class ValidateConfig(StageConfig):
    """Settings of the validation stage."""

    reference_frame: str = option("rig", "Frame of the reference mesh: 'rig' (truth/mesh.ply) or 'product'.",
                                  choices=("rig", "product"))
    colour_max_mm: float = option(2.0, "Distance shown at the top of the deviation colour scale, mm.", min=0.01)


def deviation(reference: trimesh.Trimesh, model: trimesh.Trimesh) -> tuple[np.ndarray, dict[str, float]]:
    """Distances (mm) of every reference vertex to the model's surface, and their figures."""
    import igl

    P = np.ascontiguousarray(reference.vertices, dtype=float)
    V = np.ascontiguousarray(model.vertices, dtype=float)
    Fc = np.ascontiguousarray(model.faces, dtype=np.int64)
    if len(P) == 0 or len(Fc) == 0:
        raise ValidationError("cannot compare an empty mesh: the reference or the model has no vertices/faces")
    d2 = igl.point_mesh_squared_distance(P, V, Fc)[0]
    d = np.sqrt(np.maximum(d2, 0.0))
    stats = {"median_mm": float(np.median(d)), "mean_mm": float(d.mean()), "p95_mm": float(np.percentile(d, 95)),
             "max_mm": float(d.max()), "vertices": int(len(d))}
    return d, stats


def deviation_image(reference: trimesh.Trimesh, d: np.ndarray, path: Path, vmax: float = 2.0, title: str = "") -> None:
    """Front (X-Z) and side (Y-Z) scatter of the reference vertices coloured by distance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    V = np.asarray(reference.vertices)
    fig, axes = plt.subplots(1, 2, figsize=(9, 6), constrained_layout=True)
    for ax, (i, name) in zip(axes, ((0, "front (X)"), (1, "side (Y)"))):
        order = np.argsort(V[:, 1 - i] * (1 if i == 0 else -1))  # far points first
        sc = ax.scatter(V[order, i], V[order, 2], c=d[order], s=2, cmap="jet", vmin=0, vmax=vmax)
        ax.set_aspect("equal")
        ax.set_xlabel(f"{name} mm")
        ax.set_ylabel("Z mm")
    fig.colorbar(sc, ax=axes, label="distance to the model, mm")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def overlay_image(job_dir: Path, model: trimesh.Trimesh, path: Path) -> bool:
    """The front and side silhouettes with the measured half-profiles and the model's own
    silhouette drawn over them (False when the views are missing)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pipeline.measure.shapes import outline_polylines
    from pipeline.measure.silhouette import load_views, vertical_profile

    try:
        views = load_views(Path(job_dir) / "views", names=("front", "right"), optional=())
    except Exception:
        return False
    mdoc = {}
    mp = Path(job_dir) / "measure" / "measurements.json"
    if mp.is_file():
        mdoc = json.loads(mp.read_text())
    fig, axes = plt.subplots(1, 2, figsize=(9, 7), constrained_layout=True)
    for ax, name in zip(axes, ("front", "right")):
        v = views[name]
        prof = vertical_profile(v)
        h, w = v.mask.shape
        u0 = float(v.origin_mm @ v.right)
        z0 = float(v.origin_mm @ -v.down)
        s = v.mm_per_px
        ax.imshow(v.mask, cmap="gray_r", alpha=0.35, extent=(u0 - s / 2, u0 + (w - 0.5) * s, z0 - (h - 0.5) * s, z0 + s / 2))
        ax.plot(prof.right, prof.z, "b-", lw=0.8, label="measured edge")
        ax.plot(prof.left, prof.z, "b-", lw=0.8)
        ax.plot(prof.centre, prof.z, "b:", lw=0.6)
        # model silhouette: section through the model's mesh
        i = 0 if name == "front" else 1
        sec = model.section(plane_origin=[0, 0, 0], plane_normal=[0, 1, 0] if i == 0 else [1, 0, 0])
        if sec is not None:
            for seg in sec.discrete:
                ax.plot(seg[:, i], seg[:, 2] + prof.z_bottom, "r-", lw=0.8)
        for rec in mdoc.get("measurements", []):
            if rec.get("z_mm") is not None and rec["view"] in ("front", "right") and rec["name"].startswith(("z_", "width", "depth", "lid", "cap", "neck", "shoulder", "dome", "cone", "seal", "crimp")):
                ax.axhline(rec["z_mm"] + prof.z_bottom, color="g", lw=0.4, alpha=0.6)
        ax.set_aspect("equal")
        ax.set_title(f"{name}: measured (blue), model (red), reference geometries (green)", fontsize=8)
        ax.set_xlabel("mm")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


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
