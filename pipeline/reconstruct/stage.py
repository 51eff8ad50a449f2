"""The reconstruct stage run on a capture folder (`reconstruct`): the calibration check, the
cameras recovered by structure from motion where it fails, the masks, the carved hull, and
``job/reconstruct/`` with its stage.json."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.errors import ReconstructionError, SegmentationError
from pipeline.reconstruct.calibration import check_calibration
from pipeline.reconstruct.capture import Capture, View, load_capture
from pipeline.reconstruct.carving import carve_hull, clip_roof, mesh_hull
from pipeline.reconstruct.config import ReconstructConfig
from pipeline.reconstruct.hull import FieldGrid
from pipeline.reconstruct.segment import BoundaryCoverage, segment_capture, uses_clean_plate
from pipeline.reconstruct.sfm import recover_views
from pipeline.stage import StageRun, open_stage

STAGE = "reconstruct"


def read_images(views: list[View]) -> dict[str, np.ndarray]:
    """Every view's image (view name -> (h, w, 3) uint8 RGB), decoded two at a time (PNG
    decoding releases the interpreter lock)."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(zip((v.name for v in views), pool.map(View.read_image, views)))


def _write_mask(path: Path, mask: np.ndarray) -> None:
    # One bit per pixel (read back as 0/255 8-bit grey): a quarter of the time of 8-bit PNG.
    if not cv2.imwrite(str(path), mask.astype(np.uint8) * 255, [cv2.IMWRITE_PNG_BILEVEL, 1]):
        raise ReconstructionError(f"cannot write mask {path}")


def _write_masks(folder: Path, masks: dict[str, np.ndarray]) -> None:
    """``folder/<view>.png`` for every mask (``folder`` is made)."""
    folder.mkdir()
    with ThreadPoolExecutor(max_workers=2) as pool:  # PNG encoding releases the interpreter lock
        list(pool.map(lambda item: _write_mask(folder / f"{item[0]}.png", item[1]), masks.items()))


def _check_cameras(st: StageRun, cap: Capture, images: dict[str, np.ndarray], views: list[View], mode: str,
                   cfg: ReconstructConfig) -> tuple[list[View], str]:
    """The calibration check (``results["calibration"]``, a warning per moved camera): the
    views left to carve with and the mode (sfm when more than half of the cameras moved and
    ``cfg.auto_sfm``)."""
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
    return views, mode


def _recover_cameras(st: StageRun, cap: Capture, images: dict[str, np.ndarray],
                     cfg: ReconstructConfig) -> tuple[Capture, list[View]]:
    """The cameras from the images themselves (``results["sfm"]``, a warning per view left
    out): the capture with the placed views, and those views."""
    with st.timed("sfm"):
        views, st.results["sfm"] = recover_views(cap, images, None, cfg.sfm)
    cap = replace(cap, views=views)
    for name in st.results["sfm"]["unplaced"]:
        st.warn(f"view {name} left out: structure from motion and the plate targets could not place its camera")
    return cap, views


def _segment(st: StageRun, cap: Capture, images: dict[str, np.ndarray], mode: str,
             cfg: ReconstructConfig) -> tuple[dict[str, np.ndarray], dict[str, BoundaryCoverage]]:
    """Every view's mask and the boundary coverage measured with them."""
    with st.timed("segment"):
        # Cameras that moved, or every camera when the calibration is not used: their
        # empty-rig images are lined up with the views before differencing.
        realign = set(st.results.get("calibration", {}).get("moved", [])) if mode == "calibrated" else {v.camera for v in cap.views}
        coverage: dict = {}
        masks = segment_capture(cap, cfg.segment, images, realign, coverage)
    return masks, coverage


def _views_with_product(st: StageRun, views: list[View], masks: dict[str, np.ndarray], capture_dir: Path) -> list[View]:
    """The views whose mask holds a product (a warning names the others); `SegmentationError`
    when fewer than 3 do."""
    empty = [n for n, m in masks.items() if not m.any()]
    if empty:
        st.warn(f"no product found in {len(empty)} view(s): {', '.join(empty[:8])}{' ...' if len(empty) > 8 else ''}")
    used = [v for v in views if masks[v.name].any()]
    if len(used) < 3:
        raise SegmentationError(f"the product was found in only {len(used)} view(s) of {capture_dir}, at least 3 are needed")
    return used


def _carve(st: StageRun, cap: Capture, used: list[View], masks: dict[str, np.ndarray], coverage: dict[str, BoundaryCoverage],
           images: dict[str, np.ndarray], cfg: ReconstructConfig) -> FieldGrid:
    """The hull's field from the views' masks (``results["segmentation"]``: which kind of masks
    set the misses tolerated), its roof cut (``results["top_plane"]``) with ``cfg.clip_top``."""
    clean = uses_clean_plate(cap, cfg.segment)
    st.results["segmentation"] = "clean_plate" if clean else "modelled_background"
    carve_cfg = cfg if cfg.tolerated_misses >= 0 else replace(cfg, tolerated_misses=0 if clean else 1)
    with st.timed("carve"):
        grid = carve_hull(used, [masks[v.name] for v in used], cap.plate_diameter, carve_cfg,
                          [coverage.get(v.name) for v in used])
    if cfg.clip_top:
        with st.timed("top_plane"):
            grid, st.results["top_plane"] = clip_roof(grid, used, images, cfg)
    return grid


def _write_mesh(st: StageRun, grid: FieldGrid, cfg: ReconstructConfig) -> None:
    """``mesh.ply`` from the field and its statistics (``results["mesh"]``)."""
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


def reconstruct(capture_dir: Path, job_dir: Path, config: ReconstructConfig | None = None) -> dict[str, Any]:
    """Run the reconstruct stage on ``capture_dir``; writes ``job_dir/reconstruct``; returns its stage.json content.

    Raises `CaptureFolderError` / `ImageError` for a capture that does not match its contract,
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
            views, mode = _check_cameras(st, cap, images, views, mode, cfg)
        if mode == "sfm":
            # The cameras from the images themselves: segmentation and carving use them.
            cap, views = _recover_cameras(st, cap, images, cfg)
        masks, coverage = _segment(st, cap, images, mode, cfg)
        _write_masks(st.dir / "masks", masks)
        used = _views_with_product(st, views, masks, capture_dir)
        grid = _carve(st, cap, used, masks, coverage, images, cfg)
        _write_mesh(st, grid, cfg)
        st.results["views_used"] = [v.name for v in used]
        st.results["mode"] = mode
    return {"dir": str(Path(job_dir) / STAGE), "warnings": st.warnings, "results": st.results, "timings_s": st.timings}
