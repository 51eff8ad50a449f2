"""SfM mode: the cameras recovered from the images themselves, in the rig (plate) frame, mm.

When the rig calibration is missing or off (cameras knocked since the last calibration), the
views' poses are recovered by structure from motion (pycolmap: SIFT features, matching,
incremental mapping) and put into the rig frame by the plate's coded targets:

1. Structure from motion runs on the views of ``SfmConfig.positions`` turntable positions
   (one by default). At one turntable position the whole scene, backdrop included, stands
   still, so every feature is consistent (with several positions, features are kept on the
   product masks and the plate targets only: the backdrop does not turn). SIFT matches are
   joined by the plate targets' corners, matched by marker id, so that the low cameras that
   see the plate nearly edge-on register too. Intrinsics come from rig.json's K and
   distortion (what a camera's datasheet gives: "calibration withheld" means the poses are
   unknown, not the lenses); focal lengths can be refined (``refine_focal``, off by default:
   with one view per camera the focal length trades against the distance).
2. Metric scale and frame: the plate's ArUco markers are detected in the registered views,
   their corners triangulated with the recovered poses, and a similarity (Umeyama) fits
   them to the printed layout of rig.json (``plate.targets``). The corner residual (mm)
   and the error of the triangulated marker edges against the printed size (%) say how
   good the metric frame is (the detector places corners a fraction of a pixel inside the
   printed square, so the edges come out about 1 % short at 1280 px; the marker centres, and
   with them the scale, are not biased).
3. A registered view below the plate (a mirror image of the targets through it, which coplanar
   targets seen edge-on allow) or whose targets re-project too far is rejected. The other
   views are placed by their turntable angles: the cameras stand still while the plate turns,
   so a camera's view at angle ``a`` is its pose at angle 0 rotated by ``-a`` about the
   turntable axis (the rig frame's Z axis through the plate centre). A camera with no good
   registered view is placed from its plate targets alone (IPPE + refinement over all its
   views, the solution above the plate), or left out when it sees too few of them.
4. Optionally every view's targets are re-projected through its recovered pose (median px
   per view), which checks the placement by turntable angle too.

pycolmap works in a temporary folder that is removed afterwards; nothing is written into
the capture or the job folder.

Here: the settings (`SfmConfig`) and `recover_views`. Step 1 (pycolmap) is in
`pipeline.reconstruct.sfm_colmap`, the plate targets' part of steps 2-4 in
`pipeline.reconstruct.sfm_targets`, the poses by turntable angle in
`pipeline.reconstruct.sfm_poses` (`views_from_report`, importable from here too).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.errors import ReconstructionError
from pipeline.reconstruct.calibration import detect_targets
from pipeline.reconstruct.capture import Capture, View
from pipeline.reconstruct.sfm_colmap import register_views
from pipeline.reconstruct.sfm_poses import Pose, _select_views, _turntable_axis, camera_poses_at_zero, views_from_report
from pipeline.reconstruct.sfm_targets import check_views, fit_plate_frame, pnp_camera, reject_views
from pipeline.stage import StageConfig, option

__all__ = ["SfmConfig", "recover_views", "views_from_report", "MATCHING"]

log = logging.getLogger(__name__)

MATCHING = ("exhaustive", "sequential")


@dataclass
class SfmConfig(StageConfig):
    """Settings of structure from motion (reconstruct mode ``sfm``)."""

    positions: int = option(1, "Turntable positions whose views go into structure from motion; the views of the other positions are placed by their turntable angles.", min=1, max=360)
    max_image_size: int = option(960, "Longest image side for feature extraction, px (images are scaled down to it; 0: full size).", min=0, max=16384)
    max_features: int = option(4096, "Most SIFT features per image.", min=256, max=65536)
    peak_threshold: float = option(0.004, "SIFT peak threshold (lower: more features on the plate's low-contrast print and plain products).", min=0.0005, max=0.05)
    upsample_below: int = option(800, "Images whose longest side for extraction is at most this many px are first upsampled twice (SIFT's first octave -1: finer features at four times the cost).", min=0, max=16384)
    matching: str = option("exhaustive", "Image pairs matched: exhaustive (every pair) or sequential (each view with its neighbours in rig.json order).", choices=MATCHING)
    sequential_overlap: int = option(8, "Neighbours on either side each view is matched with in sequential matching.", min=1, max=100)
    target_tracks: bool = option(True, "Add the plate targets' corners (ArUco, matched by id) to the SIFT matches: views that see the plate edge-on or little texture register by them.")
    refine_focal: bool = option(False, "Refine every camera's focal length in bundle adjustment (starting from rig.json's K; with one view per camera it is poorly constrained and trades against the distance to the product).")
    min_registered_fraction: float = option(0.6, "Fewest SfM views that must register, as a fraction of those given to it.", min=0.05, max=1.0)
    min_targets: int = option(3, "Fewest plate targets (ArUco markers) triangulated from the registered views for the metric frame.", min=2, max=1000)
    max_view_target_px: float = option(2.0, "A registered view whose plate targets re-project farther than this (median, px) after the metric fit, or that lies below the plate, is rejected (and its camera placed from the other positions or its targets).", min=0.5, max=1000.0)
    max_target_residual_mm: float = option(1.5, "Largest RMS distance between triangulated target corners and the printed layout after the similarity fit, mm.", min=0.01, max=100.0)
    check_views: bool = option(True, "Re-project every view's plate targets through its recovered pose and report the error per view.")
    threads: int = option(-1, "Threads for pycolmap (-1: every core).", min=-1, max=256)
    seed: int = option(0, "Random seed of pycolmap's RANSAC and mapping (same images, same cameras).", min=0, max=2**31 - 1)


def recover_views(
    capture: Capture, images: dict[str, np.ndarray], masks: dict[str, np.ndarray] | None = None,
    cfg: SfmConfig | None = None,
) -> tuple[list[View], dict[str, Any]]:
    """The capture's views with K, R and t recovered by structure from motion, rig frame, mm.

    ``images``: view name -> RGB image (as read by `View.read_image`). ``masks`` (optional,
    view name -> bool product mask): features are kept on the dilated product and the plate
    targets only; needed only when several turntable positions go into SfM (the backdrop
    does not turn with the plate). rig.json is used for the intrinsics (starting values),
    the turntable angles and the plate's target layout, never for the poses.

    Returns the placed views (a camera that could be placed by neither SfM nor its targets is
    left out, and named in the report) and a report: registered views, mean reprojection
    error, the metric frame's residuals, per-step seconds, and every recovered camera
    (``cameras``: K, dist, R, t at turntable angle 0, rig frame, mm, as in rig.json).
    Raises `ReconstructionError` when too few views register or too few plate targets are found.
    """
    import pycolmap  # a heavy dependency that only SfM mode needs

    cfg = cfg or SfmConfig()
    cfg.validate()
    timings: dict[str, float] = {}
    if not capture.markers or not capture.aruco_dictionary:
        raise ReconstructionError(
            f"{capture.root / 'rig.json'} lists no plate targets (plate.targets.markers): SfM mode needs "
            "the printed target layout for the metric scale and the rig frame"
        )
    axis, origin = _turntable_axis(capture)
    sfm_views = _select_views(capture, cfg.positions)
    names = [v.name for v in sfm_views]
    by_name = {v.name: v for v in capture.views}
    known = {m["id"]: m["corners"] for m in capture.markers}

    t0 = time.perf_counter()
    detections = {n: detect_targets(images[n], capture.aruco_dictionary) for n in names}
    timings["targets_detect"] = time.perf_counter() - t0
    _require_targets(capture, detections, known, names, sfm_views, cfg)

    pycolmap.set_random_seed(cfg.seed)
    quiet = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(quiet, 1)  # pycolmap's progress lines: warnings and errors only
    try:
        return _recover(pycolmap, capture, images, masks, cfg, timings, axis, origin, sfm_views, names, by_name, known, detections)
    finally:
        pycolmap.logging.minloglevel = quiet


def _require_targets(capture: Capture, detections: dict[str, dict[int, np.ndarray]], known: dict[int, np.ndarray],
                     names: list[str], sfm_views: list[View], cfg: SfmConfig) -> None:
    """`ReconstructionError` unless ``cfg.min_targets`` printed targets are each found in two
    or more of the SfM views (``detections``: view name -> target id -> corners)."""
    seen = {}
    for found in detections.values():
        for mid in found:
            if mid in known:
                seen[mid] = seen.get(mid, 0) + 1
    usable = sorted(m for m, k in seen.items() if k >= 2)
    if len(usable) < cfg.min_targets:
        raise ReconstructionError(
            f"only {len(usable)} of the {len(known)} plate targets of {capture.root / 'rig.json'} "
            f"({capture.aruco_dictionary}) were found in two or more of the {len(names)} views at turntable "
            f"{sfm_views[0].turntable_deg:g} deg, at least {cfg.min_targets} are needed for the metric scale "
            "and frame (are the targets covered, out of view, or of another dictionary?)"
        )


def _recover(pycolmap: Any, capture: Capture, images: dict[str, np.ndarray], masks: dict[str, np.ndarray] | None,
             cfg: SfmConfig, timings: dict[str, float], axis: np.ndarray, origin: np.ndarray, sfm_views: list[View],
             names: list[str], by_name: dict[str, View], known: dict[int, np.ndarray],
             detections: dict[str, dict[int, np.ndarray]]) -> tuple[list[View], dict[str, Any]]:
    """`recover_views`' steps after the target detection: structure from motion, the metric
    frame from the plate targets, the views it contradicts rejected, every camera placed."""
    reg = register_views(pycolmap, capture, images, masks, cfg, timings, sfm_views, names, by_name, known, detections)
    log.info("SfM: %d models, largest %d of %d views, %d points, %.3f px; %s", reg.models, len(reg.registered), len(names),
             reg.points, reg.reprojection_px, timings)

    # Metric frame from the plate targets.
    t0 = time.perf_counter()
    fit = fit_plate_frame(reg.poses, {n: detections[n] for n in reg.poses}, known, capture.marker_size, cfg)
    timings["targets"] = time.perf_counter() - t0
    rig_poses = _in_rig_frame(reg.poses, fit)
    # A view that registered on (near-)planar structure seen edge-on can come out mirrored
    # through the plate (below it, same image of the targets) or otherwise off: keep the views
    # above the plate whose targets re-project within tolerance.
    rejected = reject_views(rig_poses, detections, known, cfg.max_view_target_px)

    # Every camera's pose at turntable angle 0, then every view.
    t0 = time.perf_counter()
    cam_pose = camera_poses_at_zero(rig_poses, by_name, axis, origin)
    placed_by_targets = _place_by_targets(capture, images, cam_pose, known, axis, origin, detections)
    cameras = {cid: {"K": K.tolist(), "dist": d.tolist(), "R": R.tolist(), "t": t.tolist()}
               for cid, (K, d, R, t) in sorted(cam_pose.items())}
    out = views_from_report(capture, {"cameras": cameras})
    timings["place"] = time.perf_counter() - t0
    unplaced = [v.name for v in capture.views if v.camera not in cam_pose]
    if len(out) < 3:
        raise ReconstructionError(
            f"only {len(out)} of the {len(capture.views)} views of {capture.root} could be placed (SfM registered "
            f"{len(reg.registered)}, plate targets placed cameras {placed_by_targets or 'none'}); at least 3 are needed"
        )
    report: dict[str, Any] = {
        "sfm_views": len(names),
        "registered": len(reg.registered),
        "registered_views": sorted(reg.registered),
        "not_registered": [n for n in names if n not in reg.registered],
        "rejected": rejected,
        "views_total": len(capture.views),
        "views_placed": len(out),
        "placed_by_turntable": sum(1 for v in out if v.name not in rig_poses and v.camera not in placed_by_targets),
        "cameras_placed_by_targets": placed_by_targets,
        "unplaced": unplaced,
        "points": reg.points,
        "reprojection_px": round(reg.reprojection_px, 4),
        "intrinsics": "rig.json K and distortion as starting values" + (", focal lengths refined" if cfg.refine_focal else ", held fixed"),
        "targets": fit["report"],
        "cameras": cameras,
    }
    if cfg.check_views:
        t0 = time.perf_counter()
        report["target_check"] = check_views(out, images, known, capture.aruco_dictionary, detections)
        timings["check"] = time.perf_counter() - t0
    report["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    return out, report


def _in_rig_frame(sfm_poses: dict[str, Pose], fit: dict[str, Any]) -> dict[str, Pose]:
    """The SfM-frame poses moved into the rig frame by the plate frame's similarity ``fit``."""
    s, Q, T = fit["scale"], fit["rotation"], fit["translation"]
    rig_poses = {}
    for n, (K, dist, R_s, t_s) in sfm_poses.items():
        R = R_s @ Q.T
        rig_poses[n] = (K, dist, R, s * t_s - R @ T)
    return rig_poses


def _place_by_targets(capture: Capture, images: dict[str, np.ndarray], cam_pose: dict[str, Pose],
                      known: dict[int, np.ndarray], axis: np.ndarray, origin: np.ndarray,
                      detections: dict[str, dict[int, np.ndarray]]) -> list[str]:
    """The cameras no registered view placed, placed from their plate targets alone where they
    can be (`pnp_camera`; added to ``cam_pose``); returns those placed so."""
    placed_by_targets = []
    for cid in sorted({v.camera for v in capture.views} - set(cam_pose)):
        pose = pnp_camera(capture, images, cid, known, axis, origin, detections)
        if pose is not None:
            cam_pose[cid] = pose
            placed_by_targets.append(cid)
    return placed_by_targets
