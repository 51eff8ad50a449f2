"""The reconstruct stage: capture folder -> product masks and a watertight mesh in the rig frame.

    from pipeline.reconstruct import ReconstructConfig, reconstruct
    result = reconstruct(Path("capture"), Path("job"))   # writes job/reconstruct/

Outputs under ``job/reconstruct/``:
  ``masks/<view>.png``  0/255 product masks, one per view;
  ``mesh.ply``          the visual hull, rig frame, mm, watertight, normals outward;
  ``stage.json``        inputs, config, timings, warnings, and results (calibration check,
                        mesh statistics).

Calibrated mode carves the visual hull of the silhouettes as a signed distance field (see
`pipeline.reconstruct.hull`). Known limits of a visual hull: it cannot see recesses (a can's
sunken lid, a bottle's concave base) and it is slightly too big where no view lies in the
plane of a flat face (a shallow tent over the faces of a box between camera directions)
and over flat tops (a roof whose height is the top's radius times the slope of the
lowest line of sight). The roof over a flat top is cut where a plane sweep finds the top
in the images (`pipeline.reconstruct.planes`); the tent over a box's side faces stays.

SfM mode (``mode="sfm"``, and automatically when the calibration check flags more than half
of the cameras as moved, ``auto_sfm``) recovers the cameras from the images and the plate's
coded targets (`pipeline.reconstruct.sfm`), then segments and carves with them; its report
is ``results["sfm"]``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.errors import ReconstructionError, SegmentationError
from pipeline.reconstruct.calibration import check_calibration
from pipeline.reconstruct.capture import Capture, View, load_capture
from pipeline.reconstruct.hull import FieldGrid, SilhouetteField, carve_field, mesh_field
from pipeline.reconstruct.planes import clip_above, clip_loss_mm, find_top_plane, silhouette_top
from pipeline.reconstruct.segment import SegmentConfig, segment_capture, uses_clean_plate
from pipeline.reconstruct.sfm import SfmConfig, recover_views
from pipeline.stage import StageConfig, open_stage, option

__all__ = [
    "ReconstructConfig", "reconstruct", "reconstruct_from_masks", "carve_hull", "clip_roof", "mesh_hull", "load_capture", "Capture", "View",
    "SegmentConfig", "segment_capture", "check_calibration",
]

STAGE = "reconstruct"
MODES = ("calibrated", "sfm")


@dataclass
class ReconstructConfig(StageConfig):
    """Settings of the reconstruct stage."""

    mode: str = option("calibrated", "calibrated: carve with the rig calibration; sfm: recover the cameras by structure from motion.", choices=MODES)
    voxel_mm: float = option(1.0, "Finest grid step of the distance-field carving, mm (marching cubes on the distance field places the surface to a fraction of it: 0.5 mm gains under 0.02 mm on the simulated rig at four times the cost).", min=0.05, max=10.0)
    coarse_mm: float = option(8.0, "Grid step of the first carving pass over the whole plate, mm.", min=0.5, max=50.0)
    max_height_mm: float = option(450.0, "Tallest product the carving looks for, mm above the plate.", min=10.0, max=2000.0)
    tolerated_misses: int = option(-1, "Views a point may fall outside of and still be carved in (0: the exact visual hull; 1-2 tolerate silhouettes that lost part of the product, at the cost of concavities only one view sees; -1: 0 with clean-plate masks, 1 with modelled backgrounds).", min=-1, max=5)
    keep_largest: bool = option(True, "Keep only the largest connected piece of the hull (a product is one piece).")
    clip_top: bool = option(True, "Cut the hull's roof over a flat top at the plane where the views' images agree (plane sweep, `pipeline.reconstruct.planes`).")
    clip_silhouettes: bool = option(False, "Where the images show no top plane, cut the hull's roof at the lowest height no low view's silhouette notices (`pipeline.reconstruct.planes.silhouette_top`: a flat top within about a voxel; but where every camera looks down on the top, a dome's cap is as hidden as a roof and loses its top few mm, so it is off unless the products have flat tops).")
    clip_max_loss_mm: float = option(0.5, "A top plane is cut only where no low view's silhouette would lose more than this (99th percentile, mm): a roof is hidden behind the product in every view, a can's rim or a cone's tip is not.", min=0.0, max=10.0)
    check_calibration: bool = option(True, "Re-project the plate targets and flag cameras that moved.")
    calibration_tolerance_px: float = option(3.0, "Median target re-projection error above which a camera counts as moved, px.", min=0.1, max=100.0)
    exclude_moved_cameras: bool = option(True, "Leave out of the carving the views of cameras the calibration check flags as moved.")
    segment: SegmentConfig = field(default_factory=SegmentConfig, metadata={"help": "Segmentation settings."})
    auto_sfm: bool = option(True, "Switch to mode sfm when the calibration check flags more than half of the cameras as moved.")
    sfm: SfmConfig = field(default_factory=SfmConfig, metadata={"help": "Structure-from-motion settings (mode sfm)."})

    def validate(self) -> None:
        super().validate()
        self.segment.validate()
        self.sfm.validate()


def read_images(views: list[View]) -> dict[str, np.ndarray]:
    """Every view's image (view name -> (h, w, 3) uint8 RGB), decoded two at a time (PNG
    decoding releases the interpreter lock)."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(zip((v.name for v in views), pool.map(View.read_image, views)))


def _write_mask(path: Path, mask: np.ndarray) -> None:
    # One bit per pixel (read back as 0/255 8-bit grey): a quarter of the time of 8-bit PNG.
    if not cv2.imwrite(str(path), mask.astype(np.uint8) * 255, [cv2.IMWRITE_PNG_BILEVEL, 1]):
        raise ReconstructionError(f"cannot write mask {path}")


def carve_hull(views: list[View], masks: list[np.ndarray], plate_diameter: float, cfg: ReconstructConfig,
               coverage: list | None = None) -> FieldGrid:
    """The visual-hull field of calibrated silhouettes over the plate (`carve_field`);
    ``coverage``: per view the `BoundaryCoverage` of its mask or None."""
    misses = cfg.tolerated_misses if cfg.tolerated_misses >= 0 else 0
    field_ = SilhouetteField.from_masks(views, masks, misses=misses, coverage=coverage)
    r = plate_diameter / 2
    bounds = (np.array([-r, -r, 0.0]), np.array([r, r, cfg.max_height_mm]))
    return carve_field(field_, bounds, cfg.voxel_mm, cfg.coarse_mm)


def mesh_hull(grid: FieldGrid, cfg: ReconstructConfig) -> "trimesh.Trimesh":  # noqa: F821
    """The watertight mesh of a carved field; `ReconstructionError` when it holds no product."""
    mesh = mesh_field(grid, keep_largest=cfg.keep_largest)
    if len(mesh.faces) == 0 or mesh.volume <= (4 * cfg.voxel_mm) ** 3:
        raise ReconstructionError("no product: the carved hull is empty or smaller than a few voxels, the views do not agree on a product")
    return mesh


def clip_roof(grid: FieldGrid, views: list[View], images: dict[str, np.ndarray], cfg: ReconstructConfig) -> tuple[FieldGrid, dict]:
    """``grid`` cut at the product's flat top when the images show one (`find_top_plane`)
    and no silhouette loses by it (`clip_loss_mm`); failing that (a top too plain for the views
    to agree on), at the lowest height the silhouettes allow (`silhouette_top`, with
    ``cfg.clip_silhouettes``); the report says what was done (``method``: images, silhouettes)."""
    top = find_top_plane(grid, views, images)
    rep = top.report()
    if top.found:
        loss = clip_loss_mm(grid, views, top.height_mm)
        rep["silhouette_loss_mm"] = round(loss, 3)
        if loss <= cfg.clip_max_loss_mm:
            rep["method"] = "images"
            return clip_above(grid, top.height_mm), rep
        rep.update(found=False, clipped_mm=0.0, reason=f"cutting at {top.height_mm:.2f} mm would take {loss:.2f} mm off a silhouette (at most {cfg.clip_max_loss_mm} mm)")
    if not cfg.clip_silhouettes:
        return grid, rep
    cut, loss = silhouette_top(grid, views)
    clipped = float(top.hull_top_mm) - cut
    if clipped <= 0:
        return grid, rep
    rep.update(found=True, method="silhouettes", height_mm=round(cut, 3), clipped_mm=round(clipped, 3),
               silhouette_loss_mm=round(loss, 3),
               reason=f"{rep['reason']}; cut where the silhouettes allow" if rep.get("reason") else "")
    return clip_above(grid, cut), rep


def reconstruct_from_masks(
    views: list[View], masks: list[np.ndarray], plate_diameter: float, cfg: ReconstructConfig
) -> tuple["trimesh.Trimesh", FieldGrid]:  # noqa: F821
    """Carve and mesh the visual hull of calibrated silhouettes (no files written, no roof
    cut: that needs the images, `clip_roof`)."""
    grid = carve_hull(views, masks, plate_diameter, cfg)
    return mesh_hull(grid, cfg), grid


def reconstruct(capture_dir: Path, job_dir: Path, config: ReconstructConfig | None = None) -> dict[str, Any]:
    """Run the reconstruct stage on ``capture_dir``; writes ``job_dir/reconstruct``; returns its stage.json content.

    Raises `CaptureError` / `ImageError` for a capture that does not match its contract,
    `SegmentationError` when no view shows a product, `ReconstructionError` when the views
    carve nothing; the job folder is left as it was.
    """
    cfg = config or ReconstructConfig()
    mode = cfg.mode
    capture_dir = Path(capture_dir)
    with open_stage(job_dir, STAGE, inputs={"capture": str(capture_dir.resolve())}, config=cfg) as st:
        with st.timed("load"):
            cap = load_capture(capture_dir)
            images = read_images(cap.views)
        views = list(cap.views)
        if cfg.check_calibration:
            with st.timed("calibration_check"):
                calib = check_calibration(cap, images, cfg.calibration_tolerance_px)
            st.results["calibration"] = calib
            for cid in calib["moved"]:
                st.warn(f"camera {cid} moved: its plate targets re-project {calib['cameras'][cid]['median_px']} px "
                        f"(median) from where rig.json puts them, tolerance {cfg.calibration_tolerance_px} px; recalibrate the rig")
            n_cams = len({v.camera for v in cap.views})
            if mode == "calibrated" and cfg.auto_sfm and len(calib["moved"]) > n_cams / 2:
                mode = "sfm"
                st.warn(f"{len(calib['moved'])} of {n_cams} cameras moved since calibration: cameras recovered by structure from motion (mode sfm)")
            if calib["moved"] and cfg.exclude_moved_cameras and mode == "calibrated":
                views = [v for v in views if v.camera not in calib["moved"]]
                if not views:
                    raise ReconstructionError("every camera moved since calibration: no view left to carve with")
        if mode == "sfm":
            # The cameras from the images themselves: segmentation and carving use them.
            with st.timed("sfm"):
                views, st.results["sfm"] = recover_views(cap, images, None, cfg.sfm)
            cap = replace(cap, views=views)
            for name in st.results["sfm"]["unplaced"]:
                st.warn(f"view {name} left out: structure from motion and the plate targets could not place its camera")
        with st.timed("segment"):
            # Cameras that moved, or every camera when the calibration is not used: their
            # empty-rig images are lined up with the views before differencing.
            realign = set(st.results.get("calibration", {}).get("moved", [])) if mode == "calibrated" else {v.camera for v in cap.views}
            coverage: dict = {}
            masks = segment_capture(cap, cfg.segment, images, realign, coverage)
        (st.dir / "masks").mkdir()
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=2) as pool:  # PNG encoding releases the interpreter lock
            list(pool.map(lambda item: _write_mask(st.dir / "masks" / f"{item[0]}.png", item[1]), masks.items()))
        empty = [n for n, m in masks.items() if not m.any()]
        if empty:
            st.warn(f"no product found in {len(empty)} view(s): {', '.join(empty[:8])}{' ...' if len(empty) > 8 else ''}")
        used = [v for v in views if masks[v.name].any()]
        if len(used) < 3:
            raise SegmentationError(f"the product was found in only {len(used)} view(s) of {capture_dir}, at least 3 are needed")
        clean = uses_clean_plate(cap, cfg.segment)
        st.results["segmentation"] = "clean_plate" if clean else "modelled_background"
        carve_cfg = cfg if cfg.tolerated_misses >= 0 else replace(cfg, tolerated_misses=0 if clean else 1)
        with st.timed("carve"):
            grid = carve_hull(used, [masks[v.name] for v in used], cap.plate_diameter, carve_cfg,
                              [coverage.get(v.name) for v in used])
        if cfg.clip_top:
            with st.timed("top_plane"):
                grid, st.results["top_plane"] = clip_roof(grid, used, images, cfg)
        with st.timed("mesh"):
            mesh = mesh_hull(grid, cfg)
        mesh.export(st.dir / "mesh.ply")
        st.outputs.update({"mesh": "mesh.ply", "masks": "masks"})
        lo, hi = mesh.bounds
        st.results["mesh"] = {
            "frame": "rig", "units": "mm", "vertices": len(mesh.vertices), "faces": len(mesh.faces),
            "watertight": bool(mesh.is_watertight), "volume_mm3": float(mesh.volume),
            "bounds_mm": [lo.tolist(), hi.tolist()], "voxel_mm": grid.spacing, "field_evaluations": grid.evaluated,
        }
        st.results["views_used"] = [v.name for v in used]
        st.results["mode"] = mode
    return {"dir": str(Path(job_dir) / STAGE), "warnings": st.warnings, "results": st.results, "timings_s": st.timings}
