"""The views stage: the reconstruction in the product frame and its six metric orthographic
views, plus one diagonal view (``front_right``, looking at the front-right vertical edge) that
measures a section's shape between its axes (a linear bottle's squareness).

    from pipeline.views import ViewsConfig, make_views
    make_views(Path("job"))          # reads job/reconstruct/, writes job/views/

Outputs under ``job/views/``:
  ``silhouette_<name>.png``  0/255 binary silhouettes (classifier, measurements);
  ``color_<name>.png``       colour orthophotos projected from the camera images (dashboard);
  ``mesh.ply``               the reconstruction in the product frame, mm;
  ``views.json``             scale, and for every view its pixel axes and the product-frame
                             position (mm) of the centre of pixel (0, 0);
  ``stage.json``.

A product-frame point P appears in view ``v`` at column ``(P - origin_mm) . right / mm_per_px``
and row ``(P - origin_mm) . down / mm_per_px``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh

from pipeline.errors import StageInputError
from pipeline.stage import StageConfig, open_stage, option, read_stage
from pipeline.views.orient import product_pose
from pipeline.views.raster import rasterize

STAGE = "views"

_H = float(np.sqrt(0.5))

#: name -> (look direction, image right, image down), product frame. Front looks along +Y
#: (front face toward -Y), the right view along -X (docs/architecture.md, Units and frames).
VIEW_AXES: dict[str, tuple[tuple[float, float, float], ...]] = {
    "front": ((0, 1, 0), (1, 0, 0), (0, 0, -1)),
    "rear": ((0, -1, 0), (-1, 0, 0), (0, 0, -1)),
    "right": ((-1, 0, 0), (0, 1, 0), (0, 0, -1)),
    "left": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),
    "top": ((0, 0, -1), (1, 0, 0), (0, -1, 0)),
    "bottom": ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
    # 45 degrees between the front and the right view: its half-width at height z is the
    # section's extent along (1, 1, 0) / sqrt(2), which the front, side and top views cannot see
    # where the widest sections hide the others from the top
    "front_right": ((-_H, _H, 0), (_H, _H, 0), (0, 0, -1)),
}
#: The six views of the paper (the diagonal one is for measurement only).
SIX_VIEWS = ("front", "rear", "left", "right", "top", "bottom")


@dataclass
class ViewsConfig(StageConfig):
    """Settings of the orthographic views."""

    mm_per_px: float = option(0.2, "Scale of every orthographic view, mm per pixel.", min=0.01, max=10.0)
    margin_mm: float = option(2.0, "Empty border around the product in every view, mm.", min=0.0, max=100.0)
    color: bool = option(True, "Also write colour orthophotos projected from the capture images.")


@dataclass
class OrthoView:
    """One rendered orthographic view."""

    name: str
    silhouette: np.ndarray
    """(h, w) bool."""
    depth: np.ndarray
    """(h, w) float, mm along the look direction from the product origin; inf where empty."""
    origin_mm: np.ndarray
    """(3,) product-frame position of the centre of pixel (0, 0), mm."""
    look: np.ndarray
    right: np.ndarray
    down: np.ndarray
    mm_per_px: float

    def to_json(self) -> dict[str, Any]:
        h, w = self.silhouette.shape
        return {"width": w, "height": h, "origin_mm": self.origin_mm.tolist(), "right": self.right.tolist(),
                "down": self.down.tolist(), "look": self.look.tolist(), "mm_per_px": self.mm_per_px}

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """Product-frame surface points (n, 3) seen in the silhouette, and their (n, 2) pixel (row, col)."""
        ii, jj = np.nonzero(self.silhouette)
        P = (self.origin_mm + jj[:, None] * self.mm_per_px * self.right + ii[:, None] * self.mm_per_px * self.down
             + self.depth[ii, jj][:, None] * self.look)
        return P, np.stack([ii, jj], 1)


def render_ortho(mesh: trimesh.Trimesh, name: str, mm_per_px: float = 0.2, margin_mm: float = 2.0,
                 origin_mm: np.ndarray | None = None, size: tuple[int, int] | None = None) -> OrthoView:
    """Render one orthographic view of a product-frame mesh (mm).

    ``origin_mm`` and ``size`` (h, w) fix the pixel grid (to compare with another rendering);
    by default the grid covers the mesh plus ``margin_mm`` on a multiple of ``mm_per_px``.
    """
    look, right, down = (np.asarray(a, float) for a in VIEW_AXES[name])
    V = np.asarray(mesh.vertices, float)
    u = V @ right
    v = V @ down
    if origin_mm is None:
        u0 = np.floor((u.min() - margin_mm) / mm_per_px) * mm_per_px
        v0 = np.floor((v.min() - margin_mm) / mm_per_px) * mm_per_px
        w = int(np.ceil((u.max() + margin_mm - u0) / mm_per_px)) + 1
        h = int(np.ceil((v.max() + margin_mm - v0) / mm_per_px)) + 1
        origin_mm = u0 * right + v0 * down
    else:
        origin_mm = np.asarray(origin_mm, float)
        u0 = origin_mm @ right
        v0 = origin_mm @ down
        h, w = size
    xy = np.stack([(u - u0) / mm_per_px, (v - v0) / mm_per_px], 1)
    depth, _ = rasterize(xy, V @ look, mesh.faces, (h, w))
    return OrthoView(name, np.isfinite(depth), depth, origin_mm, look, right, down, mm_per_px)


def silhouette_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (h, w) bool silhouettes on the same pixel grid."""
    return float((a & b).sum() / max(int((a | b).sum()), 1))


def boundary_error_px(a: np.ndarray, b: np.ndarray) -> float:
    """Median distance (px) from the boundary pixels of silhouette ``a`` to the boundary of ``b``
    (same pixel grid; a boundary pixel is a silhouette pixel with a background 8-neighbour)."""
    def edge(m: np.ndarray) -> np.ndarray:
        m8 = m.astype(np.uint8)
        return (m8 - cv2.erode(m8, np.ones((3, 3), np.uint8))) > 0

    ea = edge(a)
    if not ea.any():
        return float("inf")
    dist = cv2.distanceTransform((~edge(b)).astype(np.uint8), cv2.DIST_L2, 5)
    return float(np.median(dist[ea]))


def shift_to_grid(sil: np.ndarray, entry: dict[str, Any], ref_entry: dict[str, Any], shape: tuple[int, int]) -> np.ndarray:
    """Silhouette ``sil`` of a view described by ``entry`` (its views.json entry) put on the pixel
    grid of ``ref_entry`` (same view name and scale, another origin), cropped to ``shape``;
    whole pixels."""
    d = np.round((np.asarray(entry["origin_mm"]) - np.asarray(ref_entry["origin_mm"])) / ref_entry["mm_per_px"]).astype(int)
    dc, dr = int(d @ np.asarray(ref_entry["right"])), int(d @ np.asarray(ref_entry["down"]))
    out = np.zeros(shape, bool)
    h, w = sil.shape
    r0, c0 = max(dr, 0), max(dc, 0)
    r1, c1 = min(dr + h, shape[0]), min(dc + w, shape[1])
    if r1 > r0 and c1 > c0:
        out[r0:r1, c0:c1] = sil[r0 - dr:r1 - dr, c0 - dc:c1 - dc]
    return out


def best_capture_view(ov: OrthoView, pose: np.ndarray, capture_views: list, centre_rig: np.ndarray):
    """The capture view that looks most nearly along this view's direction at the product."""
    look_rig = pose[:3, :3] @ ov.look
    best, score = None, -np.inf
    for cv_ in capture_views:
        d = centre_rig - cv_.centre
        d = d / np.linalg.norm(d)
        s = float(d @ look_rig)
        if s > score:
            best, score = cv_, s
    return best


def colour_orthophoto(ov: OrthoView, pose: np.ndarray, capture_views: list, images) -> np.ndarray:
    """(h, w, 3) uint8 RGB: each visible surface point coloured from the capture view that
    looks most nearly along this view's direction (white where empty). ``images`` maps a
    capture view's name to its RGB image (a dict, or a callable reading it on demand)."""
    P, ij = ov.points()
    out = np.full(ov.silhouette.shape + (3,), 255, np.uint8)
    if len(P) == 0 or not capture_views:
        return out
    X = P @ pose[:3, :3].T + pose[:3, 3]
    best = best_capture_view(ov, pose, capture_views, X.mean(axis=0))
    uv, _ = best.project(X)
    img = images(best) if callable(images) else images[best.name]
    n = len(uv)
    cols = 4096
    rows = -(-n // cols)
    m = np.full((rows * cols, 2), -1.0e6, np.float32)
    m[:n] = np.nan_to_num(uv, nan=-1.0e6)
    col = cv2.remap(img, m.reshape(rows, cols, 2), None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=(255, 255, 255))
    out[ij[:, 0], ij[:, 1]] = col.reshape(-1, 3)[:n]
    return out


def _one_blas_thread():
    """Products of (n, 3) point arrays with 3 x 3 matrices: many BLAS threads only contend."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(1, user_api="blas")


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
        cap_views, images = [], {}
        if cfg.color:
            from pipeline.reconstruct.capture import load_capture

            try:
                cap_views = load_capture(capture_dir).views
            except Exception as exc:  # colour is for the dashboard: a missing capture only warns
                st.warn(f"no colour orthophotos: cannot read the capture {capture_dir}: {exc}")

        def image(view):
            """A capture image, read on first use (each orthophoto takes one of them)."""
            if view.name not in images:
                images[view.name] = view.read_image()
            return images[view.name]
        entries = {}
        with st.timed("render"):
            for name in VIEW_AXES:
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
                entries[name] = e
        lo, hi = mesh.bounds
        doc = {"version": 1, "frame": "product", "units": "mm", "mm_per_px": cfg.mm_per_px,
               "pixel_convention": "origin_mm is the centre of pixel (0, 0); column along right, row along down",
               "pose_in_rig": pose.tolist(), "extents_mm": (hi - lo).tolist(), "mesh": "mesh.ply", "views": entries}
        (st.dir / "views.json").write_text(json.dumps(doc, indent=2))
        st.outputs.update({"views": "views.json", "mesh": "mesh.ply"})
        st.results["pose_in_rig"] = pose.tolist()
        st.results["extents_mm"] = (hi - lo).tolist()
    return {"dir": str(job_dir / STAGE), "pose_in_rig": pose, "warnings": st.warnings, "timings_s": st.timings}
