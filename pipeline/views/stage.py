"""The views stage on a job folder: ``job/reconstruct/`` in, ``job/views/`` out."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh

from pipeline.errors import StageInputError
from pipeline.reconstruct.capture import load_capture
from pipeline.stage import StageRun, open_stage, read_stage
from pipeline.views.colour import colour_orthophoto
from pipeline.views.config import ViewsConfig
from pipeline.views.orient import product_pose
from pipeline.views.ortho import SIX_VIEWS, VIEW_AXES, render_ortho

STAGE = "views"


def _one_blas_thread():
    """Products of (n, 3) point arrays with 3 x 3 matrices: many BLAS threads only contend."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(1, user_api="blas")


def _product_frame_mesh(mesh_path: Path, st: StageRun) -> tuple[trimesh.Trimesh, np.ndarray]:
    """(the reconstruction moved into the product frame, its pose in the rig); writes it as
    ``mesh.ply`` into the stage's folder. `StageInputError` for an empty reconstruction or one
    that cannot stand on the plate."""
    mesh_rig = trimesh.load(mesh_path, force="mesh", process=False)
    if len(mesh_rig.faces) == 0:
        raise StageInputError(f"{mesh_path} holds no triangles: the reconstruction is empty (nothing on the plate?)")
    with st.timed("orient"):
        try:
            pose = product_pose(mesh_rig)
        except ValueError as exc:
            raise StageInputError(f"{mesh_path}: cannot stand the reconstruction on the plate ({exc}); "
                                  "expected a product with a footprint of at least a few square millimetres") from exc
    mesh = mesh_rig  # moved into the product frame in place (the rig-frame copy is not needed again)
    mesh.apply_transform(np.linalg.inv(pose))
    mesh.export(st.dir / "mesh.ply")
    return mesh, pose


def _capture_views(capture_dir: Path, st: StageRun) -> list:
    """The capture's views (their cameras and images), for the colour orthophotos; none, with a
    warning, where the capture cannot be read (colour is for the dashboard)."""
    try:
        return load_capture(capture_dir).views
    except Exception as exc:  # colour is for the dashboard: a missing capture only warns
        st.warn(f"no colour orthophotos: cannot read the capture {capture_dir}: {exc}")
        return []


def _image_reader():
    """A function giving a capture view's image, each read on first use (each orthophoto takes
    one of them) and kept."""
    images = {}

    def image(view):
        """A capture image, read on first use (each orthophoto takes one of them)."""
        if view.name not in images:
            images[view.name] = view.read_image()
        return images[view.name]
    return image


def _write_view(st: StageRun, mesh: trimesh.Trimesh, name: str, cfg: ViewsConfig, pose: np.ndarray, cap_views: list,
                image) -> dict[str, Any]:
    """Render view ``name`` of the product-frame mesh and write its silhouette (and, for the six
    views with capture views, its colour orthophoto) into the stage's folder; its views.json entry."""
    ov = render_ortho(mesh, name, cfg.mm_per_px, cfg.margin_mm)
    sil = f"silhouette_{name}.png"
    cv2.imwrite(str(st.dir / sil), ov.silhouette.astype(np.uint8) * 255)
    e = ov.to_json()
    e["silhouette"] = sil
    if cap_views and name in SIX_VIEWS:
        col = f"color_{name}.png"
        try:
            rgb = colour_orthophoto(ov, pose, cap_views, image)
        except Exception as exc:  # an unreadable image: the dashboard lacks one photo
            st.warn(f"no colour orthophoto of the '{name}' view: {exc}")
        else:
            cv2.imwrite(str(st.dir / col), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            e["color"] = col
    return e


def make_views(job_dir: Path, config: ViewsConfig | None = None, capture_dir: Path | None = None) -> dict[str, Any]:
    """Run the views stage on ``job_dir`` (which holds a finished ``reconstruct``); writes ``job_dir/views``."""
    cfg = config or ViewsConfig()
    job_dir = Path(job_dir)
    rec = read_stage(job_dir, "reconstruct")
    mesh_path = job_dir / "reconstruct" / rec.get("outputs", {}).get("mesh", "mesh.ply")
    if not mesh_path.is_file():
        raise StageInputError(f"{mesh_path} is missing: the reconstruct stage did not write its mesh")
    capture_dir = Path(capture_dir) if capture_dir is not None else Path(rec["inputs"]["capture"])
    with open_stage(job_dir, STAGE, inputs={"mesh": str(mesh_path), "capture": str(capture_dir)}, config=cfg) as st, \
            _one_blas_thread():
        mesh, pose = _product_frame_mesh(mesh_path, st)
        cap_views = _capture_views(capture_dir, st) if cfg.color else []
        image = _image_reader()
        with st.timed("render"):
            entries = {name: _write_view(st, mesh, name, cfg, pose, cap_views, image) for name in VIEW_AXES}
        lo, hi = mesh.bounds
        doc = {"version": 1, "frame": "product", "units": "mm", "mm_per_px": cfg.mm_per_px,
               "pixel_convention": "origin_mm is the centre of pixel (0, 0); column along right, row along down",
               "pose_in_rig": pose.tolist(), "extents_mm": (hi - lo).tolist(), "mesh": "mesh.ply", "views": entries}
        (st.dir / "views.json").write_text(json.dumps(doc, indent=2))
        st.outputs.update({"views": "views.json", "mesh": "mesh.ply"})
        st.results["pose_in_rig"] = pose.tolist()
        st.results["extents_mm"] = (hi - lo).tolist()
    return {"dir": str(job_dir / STAGE), "pose_in_rig": pose, "warnings": st.warnings, "timings_s": st.timings}
