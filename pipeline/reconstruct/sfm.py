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
"""
from __future__ import annotations

import logging
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from skimage.transform import SimilarityTransform

from pipeline.errors import ReconstructionError
from pipeline.reconstruct.calibration import detect_targets
from pipeline.reconstruct.capture import Capture, View
from pipeline.stage import StageConfig, option
from rigformat import Turntable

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
    import pycolmap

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

    pycolmap.set_random_seed(cfg.seed)
    quiet = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(quiet, 1)  # pycolmap's progress lines: warnings and errors only
    try:
        return _recover(pycolmap, capture, images, masks, cfg, timings, axis, origin, sfm_views, names, by_name, known, detections)
    finally:
        pycolmap.logging.minloglevel = quiet


def _recover(pycolmap: Any, capture: Capture, images: dict[str, np.ndarray], masks: dict[str, np.ndarray] | None,
             cfg: SfmConfig, timings: dict[str, float], axis: np.ndarray, origin: np.ndarray, sfm_views: list[View],
             names: list[str], by_name: dict[str, View], known: dict[int, np.ndarray],
             detections: dict[str, dict[int, np.ndarray]]) -> tuple[list[View], dict[str, Any]]:
    with tempfile.TemporaryDirectory(prefix="sfm-") as tmp:
        tmp = Path(tmp)
        db_path = tmp / "database.db"
        image_dir = capture.views[0].image_path.parent
        use_masks = masks is not None and cfg.positions > 1
        if any(v.image_path.parent != image_dir for v in sfm_views) or use_masks:
            image_dir = tmp / "images"
            image_dir.mkdir()
            for v in sfm_views:
                _link_or_write(image_dir / f"{v.name}.png", v, images[v.name])
        rel = {v.name: (f"{v.name}.png" if image_dir.is_relative_to(tmp) else v.image_path.name) for v in sfm_views}
        reader = pycolmap.ImageReaderOptions()
        if use_masks:
            mask_dir = tmp / "masks"
            mask_dir.mkdir()
            for v in sfm_views:
                fm = _feature_mask(v, images[v.name], masks.get(v.name), capture.aruco_dictionary)
                cv2.imwrite(str(mask_dir / f"{rel[v.name]}.png"), fm.astype(np.uint8) * 255)
            reader.mask_path = str(mask_dir)
        ext = pycolmap.FeatureExtractionOptions()
        ext.max_image_size = cfg.max_image_size if cfg.max_image_size > 0 else -1
        ext.num_threads = cfg.threads
        ext.sift.max_num_features = cfg.max_features
        ext.sift.peak_threshold = cfg.peak_threshold
        side = max(max(v.width, v.height) for v in sfm_views)
        if cfg.max_image_size > 0:
            side = min(side, cfg.max_image_size)
        ext.sift.first_octave = -1 if side <= cfg.upsample_below else 0
        t0 = time.perf_counter()
        pycolmap.extract_features(db_path, image_dir, image_names=[rel[n] for n in names],
                                  camera_mode=pycolmap.CameraMode.PER_IMAGE, reader_options=reader,
                                  extraction_options=ext, device=pycolmap.Device.cpu)
        _set_intrinsics(pycolmap, db_path, {rel[n]: by_name[n] for n in names})
        timings["extract"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        mopt = pycolmap.FeatureMatchingOptions()
        mopt.num_threads = cfg.threads
        mopt.skip_geometric_verification = cfg.target_tracks
        vopt = pycolmap.TwoViewGeometryOptions()
        vopt.ransac.random_seed = cfg.seed
        if cfg.matching == "exhaustive":
            pycolmap.match_exhaustive(db_path, matching_options=mopt, verification_options=vopt, device=pycolmap.Device.cpu)
        else:
            popt = pycolmap.SequentialPairingOptions()
            popt.overlap = cfg.sequential_overlap
            popt.loop_detection = False
            pycolmap.match_sequential(db_path, matching_options=mopt, pairing_options=popt,
                                      verification_options=vopt, device=pycolmap.Device.cpu)
        if cfg.target_tracks:
            pairs = _add_target_tracks(pycolmap, db_path, {rel[n]: detections[n] for n in names}, set(known))
            pairs_path = tmp / "pairs.txt"
            pairs_path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
            pycolmap.verify_matches(db_path, pairs_path, options=vopt)
        timings["match"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = cfg.threads
        opts.random_seed = cfg.seed
        opts.mapper.random_seed = cfg.seed
        opts.triangulation.random_seed = cfg.seed
        opts.ba_refine_focal_length = cfg.refine_focal
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
        opts.mapper.abs_pose_refine_focal_length = cfg.refine_focal
        opts.mapper.abs_pose_refine_extra_params = False
        opts.extract_colors = False
        opts.min_model_size = 3
        (tmp / "sparse").mkdir()
        models = pycolmap.incremental_mapping(db_path, image_dir, tmp / "sparse", options=opts)
        timings["map"] = time.perf_counter() - t0
        if not models:
            raise ReconstructionError(
                f"structure from motion registered none of the {len(names)} views of {capture.root} "
                f"({names[0]} ...): too few features match between the views"
            )
        rec = max(models.values(), key=lambda r: r.num_reg_images())
        registered = {}
        inv_rel = {r: n for n, r in rel.items()}
        for img in rec.images.values():
            if img.has_pose:
                registered[inv_rel[img.name]] = img
        need = max(2, int(np.ceil(cfg.min_registered_fraction * len(names))))
        if len(registered) < need:
            missing = [n for n in names if n not in registered]
            raise ReconstructionError(
                f"structure from motion registered only {len(registered)} of {len(names)} views of {capture.root}, "
                f"at least {need} are needed; not registered: {', '.join(missing[:8])}{' ...' if len(missing) > 8 else ''}"
            )
        reproj_px = float(rec.compute_mean_reprojection_error())
        log.info("SfM: %d models, largest %d of %d views, %d points, %.3f px; %s", len(models), len(registered), len(names),
                 rec.num_points3D(), reproj_px, timings)
        n_points = int(rec.num_points3D())

        # Poses (world -> camera, OpenCV pixel convention) in the SfM frame.
        sfm_poses = {}
        for n, img in registered.items():
            cam = img.camera
            M = img.cam_from_world().matrix()
            sfm_poses[n] = (_K_opencv(cam), _dist(cam), M[:, :3].copy(), M[:, 3].copy())

    # Metric frame from the plate targets.
    t0 = time.perf_counter()
    fit = _fit_plate_frame(sfm_poses, {n: detections[n] for n in sfm_poses}, known, capture.marker_size, cfg)
    timings["targets"] = time.perf_counter() - t0
    s, Q, T = fit["scale"], fit["rotation"], fit["translation"]
    rig_poses = {}
    for n, (K, dist, R_s, t_s) in sfm_poses.items():
        R = R_s @ Q.T
        rig_poses[n] = (K, dist, R, s * t_s - R @ T)
    # A view that registered on (near-)planar structure seen edge-on can come out mirrored
    # through the plate (below it, same image of the targets) or otherwise off: keep the views
    # above the plate whose targets re-project within tolerance.
    rejected = {}
    for n, (K, dist, R, t) in rig_poses.items():
        z = float((-R.T @ t)[2])
        errs = [np.linalg.norm(_project(K, dist, R, t, known[m]) - uv, axis=1) for m, uv in detections[n].items() if m in known]
        med = float(np.median(np.concatenate(errs))) if len(errs) >= 2 else None
        if z <= 0 or (med is not None and med > cfg.max_view_target_px):
            rejected[n] = {"centre_z_mm": round(z, 1), "targets_median_px": None if med is None else round(med, 2)}
    for n in rejected:
        del rig_poses[n]

    # Every camera's pose at turntable angle 0, then every view.
    t0 = time.perf_counter()
    per_cam: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]] = {}
    for n, (K, dist, R, t) in rig_poses.items():
        v = by_name[n]
        Rt, tt = _turntable(axis, origin, v.turntable_deg)
        # x = R X + t = R0 (Rt X + tt) + t0: the pose at angle 0 is (R Rt^T, t - R Rt^T tt).
        R0 = R @ Rt.T
        per_cam.setdefault(v.camera, []).append((K, dist, R0, t - R0 @ tt))
    cam_pose = {cid: _average_pose(ps) for cid, ps in per_cam.items()}
    placed_by_targets = []
    for cid in sorted({v.camera for v in capture.views} - set(cam_pose)):
        pose = _pnp_camera(capture, images, cid, known, axis, origin, detections)
        if pose is not None:
            cam_pose[cid] = pose
            placed_by_targets.append(cid)
    cameras = {cid: {"K": K.tolist(), "dist": d.tolist(), "R": R.tolist(), "t": t.tolist()}
               for cid, (K, d, R, t) in sorted(cam_pose.items())}
    out = views_from_report(capture, {"cameras": cameras})
    timings["place"] = time.perf_counter() - t0
    unplaced = [v.name for v in capture.views if v.camera not in cam_pose]
    if len(out) < 3:
        raise ReconstructionError(
            f"only {len(out)} of the {len(capture.views)} views of {capture.root} could be placed (SfM registered "
            f"{len(registered)}, plate targets placed cameras {placed_by_targets or 'none'}); at least 3 are needed"
        )
    report: dict[str, Any] = {
        "sfm_views": len(names),
        "registered": len(registered),
        "registered_views": sorted(registered),
        "not_registered": [n for n in names if n not in registered],
        "rejected": rejected,
        "views_total": len(capture.views),
        "views_placed": len(out),
        "placed_by_turntable": sum(1 for v in out if v.name not in rig_poses and v.camera not in placed_by_targets),
        "cameras_placed_by_targets": placed_by_targets,
        "unplaced": unplaced,
        "points": n_points,
        "reprojection_px": round(reproj_px, 4),
        "intrinsics": "rig.json K and distortion as starting values" + (", focal lengths refined" if cfg.refine_focal else ", held fixed"),
        "targets": fit["report"],
        "cameras": cameras,
    }
    if cfg.check_views:
        t0 = time.perf_counter()
        report["target_check"] = _check_views(out, images, known, capture.aruco_dictionary, detections)
        timings["check"] = time.perf_counter() - t0
    report["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    return out, report


def _select_views(capture: Capture, positions: int) -> list[View]:
    """The views of the first ``positions`` turntable positions (by angle, as listed)."""
    angles: list[float] = []
    for v in capture.views:
        a = round(v.turntable_deg, 6)
        if a not in angles:
            angles.append(a)
    keep = set(angles[:positions])
    return [v for v in capture.views if round(v.turntable_deg, 6) in keep]


def _turntable_axis(capture: Capture) -> tuple[np.ndarray, np.ndarray]:
    tt = capture.rig.turntable if capture.rig is not None else Turntable()
    axis = np.asarray(tt.axis, float)
    origin = np.asarray(tt.origin, float)
    if axis.shape != (3,) or origin.shape != (3,) or not np.linalg.norm(axis) > 0:
        raise ReconstructionError(f"{capture.root / 'rig.json'}: turntable axis {axis.tolist()} / origin {origin.tolist()} "
                                  "is not a 3-vector (expected e.g. [0, 0, 1] and [0, 0, 0])")
    return axis / np.linalg.norm(axis), origin


def _turntable(axis: np.ndarray, origin: np.ndarray, deg: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Rt, tt)``: with the plate turned by ``deg``, the cameras see a rig-frame point X where
    they would see ``Rt X + tt`` at angle 0, so a view's pose is ``R = R0 Rt``, ``t = R0 tt + t0``.
    For the Z axis through the origin ``Rt = Rz(deg)`` and ``tt = 0``."""
    Rt = Rotation.from_rotvec(np.radians(deg) * axis).as_matrix()
    return Rt, origin - Rt @ origin


def _K_opencv(cam: Any) -> np.ndarray:
    """COLMAP camera -> OpenCV K (COLMAP puts pixel centres at +0.5, OpenCV at integers)."""
    K = np.array(cam.calibration_matrix(), float)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def _dist(cam: Any) -> np.ndarray:
    """COLMAP camera -> OpenCV distortion (k1, k2, p1, p2, k3)."""
    p = list(cam.params)
    name = cam.model_name
    if name in ("SIMPLE_RADIAL", "RADIAL"):
        return np.array([p[3], p[4] if name == "RADIAL" else 0.0, 0.0, 0.0, 0.0])
    if name == "OPENCV":
        return np.array([p[4], p[5], p[6], p[7], 0.0])
    if name == "FULL_OPENCV":
        return np.array([p[4], p[5], p[6], p[7], p[8]])
    return np.zeros(5)


def _camera_model(view: View) -> tuple[str, list[float]]:
    """The smallest COLMAP camera model that holds ``view``'s K and distortion, and its parameters
    (COLMAP puts pixel centres at +0.5). One focal length where fx = fy, so that refining it
    cannot shear the camera."""
    K, (k1, k2, p1, p2, k3) = view.K, view.dist
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
    if abs(fx - fy) <= 1e-6 * fx and not (p1 or p2 or k3):
        if not (k1 or k2):
            return "SIMPLE_PINHOLE", [fx, cx, cy]
        return "RADIAL", [fx, cx, cy, k1, k2]
    if k3:
        return "FULL_OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]
    return "OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2]


def _set_intrinsics(pycolmap: Any, db_path: Path, views: dict[str, View]) -> None:
    """Every image's camera starts from its rig.json K and distortion."""
    with pycolmap.Database.open(db_path) as db:
        for img in db.read_all_images():
            v = views[img.name]
            model, params = _camera_model(v)
            cam = pycolmap.Camera.create_from_model_name(img.camera_id, model, float(v.K[0, 0]), v.width, v.height)
            cam.params = params
            cam.has_prior_focal_length = True
            db.update_camera(cam)


def _add_target_tracks(pycolmap: Any, db_path: Path, detections: dict[str, dict[int, np.ndarray]],
                       known: set[int]) -> list[tuple[str, str]]:
    """Append every image's detected target corners to its keypoints and the corners of equal
    marker id and corner index to the (not yet verified) matches of every image pair; returns
    the pairs to verify (image names)."""
    with pycolmap.Database.open(db_path) as db:
        images = sorted(db.read_all_images(), key=lambda im: im.image_id)
        index: dict[int, dict[tuple[int, int], int]] = {}
        for im in images:
            kp = np.asarray(db.read_keypoints(im.image_id), np.float32)
            found = detections.get(im.name, {})
            keys = [(mid, c) for mid in sorted(found) if mid in known for c in range(4)]
            if not keys:
                index[im.image_id] = {}
                continue
            add = np.zeros((len(keys), kp.shape[1] if kp.ndim == 2 and kp.size else 6), np.float32)
            add[:, 0:2] = np.array([found[mid][c] for mid, c in keys]) + 0.5  # COLMAP pixel centres at +0.5
            if add.shape[1] == 6:
                add[:, 2] = add[:, 5] = 2.0  # affine shape: an isotropic 2 px feature
            elif add.shape[1] >= 3:
                add[:, 2] = 2.0
            base = len(kp) if kp.size else 0
            db.update_keypoints(im.image_id, np.vstack([kp.reshape(-1, add.shape[1]), add]) if base else add)
            index[im.image_id] = {k: base + i for i, k in enumerate(keys)}
        pairs = []
        for i, a in enumerate(images):
            for b in images[i + 1:]:
                id1, id2 = a.image_id, b.image_id
                pid = int(pycolmap.image_pair_to_pair_id(id1, id2))
                i1, i2 = pycolmap.pair_id_to_image_pair(pid)
                ka, kb = index[i1], index[i2]
                common = sorted(set(ka) & set(kb))
                m = np.asarray(db.read_matches(i1, i2), np.uint32).reshape(-1, 2) if db.exists_matches(i1, i2) else None
                if common:
                    extra = np.array([[ka[k], kb[k]] for k in common], np.uint32)
                    if m is not None:
                        db.delete_matches(i1, i2)
                        m = np.vstack([m, extra])
                    else:
                        m = extra
                    db.write_matches(i1, i2, m)
                if m is not None and len(m):
                    name = {a.image_id: a.name, b.image_id: b.name}
                    pairs.append((name[i1], name[i2]))
    return pairs


def _link_or_write(path: Path, view: View, image: np.ndarray) -> None:
    try:
        path.symlink_to(view.image_path.resolve())
    except OSError:
        if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
            raise ReconstructionError(f"cannot write the SfM working copy {path} of view {view.name}")


def _feature_mask(view: View, image: np.ndarray, mask: np.ndarray | None, dictionary: str) -> np.ndarray:
    """Where features may lie when several turntable positions are used: the dilated product
    and the plate targets' convex hull (both turn with the plate; the backdrop does not)."""
    keep = np.zeros((view.height, view.width), np.uint8)
    found = detect_targets(image, dictionary)
    if found:
        pts = np.concatenate(list(found.values())).astype(np.float32)
        cv2.fillConvexPoly(keep, cv2.convexHull(pts).astype(np.int32), 1)
    if mask is not None and mask.any():
        r = max(3, int(0.02 * max(view.width, view.height)))
        keep |= cv2.dilate(mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    if not keep.any():
        keep[:] = 1
    return keep > 0


def _undistorted_rays(uv: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2).astype(np.float64), K, dist).reshape(-1, 2)
    return np.column_stack([xy, np.ones(len(xy))])


def _triangulate(P: list[np.ndarray], rays: list[np.ndarray]) -> np.ndarray:
    """Linear multi-view triangulation (DLT) of one point from normalized rays."""
    A = []
    for M, r in zip(P, rays):
        A.append(r[0] * M[2] - r[2] * M[0])
        A.append(r[1] * M[2] - r[2] * M[1])
    _, _, vt = np.linalg.svd(np.asarray(A))
    X = vt[-1]
    return X[:3] / X[3]


def _project(K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    rvec, _ = cv2.Rodrigues(R)
    uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, t, K, dist)
    return uv.reshape(-1, 2)


def _fit_plate_frame(poses: dict[str, tuple], detections: dict[str, dict[int, np.ndarray]], known: dict[int, np.ndarray],
                     marker_size: float | None, cfg: SfmConfig) -> dict[str, Any]:
    """Triangulate the plate targets' corners in the SfM frame; similarity onto the printed layout."""
    seen: dict[int, list[str]] = {}
    for n, found in detections.items():
        for mid in found:
            if mid in known:
                seen.setdefault(mid, []).append(n)
    src, tgt, ids = [], [], []
    for mid, vs in sorted(seen.items()):
        if len(vs) < 2:
            continue
        corners = []
        for c in range(4):
            obs = [(poses[n], detections[n][mid][c]) for n in vs]
            while True:  # triangulate; drop the worst observation while any is more than 2 px off
                P = [np.column_stack([R, t]) for (_, _, R, t), _ in obs]
                rays = [_undistorted_rays(uv, K, d)[0] for (K, d, _, _), uv in obs]
                X = _triangulate(P, rays)
                err = np.array([float(np.linalg.norm(_project(K, d, R, t, X)[0] - uv)) for (K, d, R, t), uv in obs])
                if err.max() < 2.0 or len(obs) <= 2:
                    break
                obs.pop(int(np.argmax(err)))
            corners.append(X if err.max() < 2.0 else None)
        if all(c is not None for c in corners):
            src.append(np.array(corners))
            tgt.append(known[mid])
            ids.append(mid)
    if len(ids) < cfg.min_targets:
        raise ReconstructionError(
            f"only {len(ids)} plate target(s) (ids {ids}) were found in two or more registered views; at least "
            f"{cfg.min_targets} of the {len(known)} printed on the plate are needed for the metric frame "
            "(are the targets covered or out of view?)"
        )
    S, D = np.concatenate(src), np.concatenate(tgt)
    keep = np.ones(len(ids), bool)
    for _ in range(3):
        sim = SimilarityTransform.from_estimate(S[np.repeat(keep, 4)], D[np.repeat(keep, 4)])
        if not sim:
            raise ReconstructionError("the plate targets' corners are degenerate (all on one line?): no similarity fits them")
        M = np.asarray(sim.params)[:3]
        res = np.linalg.norm(S @ M[:, :3].T + M[:, 3] - D, axis=1).reshape(-1, 4).max(axis=1)
        med = float(np.median(res[keep]))
        new = res <= max(3.0 * med, 0.5)
        if new.sum() < cfg.min_targets or np.array_equal(new, keep):
            break
        keep = new
    s = float(np.cbrt(np.linalg.det(M[:, :3])))
    Q = M[:, :3] / s
    T = M[:, 3]
    fitted = S[np.repeat(keep, 4)] @ M[:, :3].T + T
    r = np.linalg.norm(fitted - D[np.repeat(keep, 4)], axis=1)
    rms = float(np.sqrt(np.mean(r ** 2)))
    if rms > cfg.max_target_residual_mm:
        raise ReconstructionError(
            f"the triangulated plate targets do not fit the printed layout: RMS corner residual {rms:.2f} mm, "
            f"at most {cfg.max_target_residual_mm} mm expected; the recovered cameras are inconsistent"
        )
    edges = []
    if marker_size:
        for q in fitted.reshape(-1, 4, 3):
            edges += [float(np.linalg.norm(q[(i + 1) % 4] - q[i])) for i in range(4)]
    edge_err = (np.asarray(edges) / float(marker_size) - 1.0) * 100 if edges else np.array([np.nan])
    report = {
        "markers_used": [int(i) for i, k in zip(ids, keep) if k],
        "markers_rejected": [int(i) for i, k in zip(ids, keep) if not k],
        "markers_printed": len(known),
        "corner_rms_mm": round(rms, 4),
        "corner_max_mm": round(float(r.max()), 4),
        "edge_error_mean_pct": round(float(np.mean(edge_err)), 4),
        "edge_error_abs_mean_pct": round(float(np.mean(np.abs(edge_err))), 4),
        "sfm_to_mm": round(s, 6),
    }
    return {"scale": s, "rotation": Q, "translation": T, "report": report}


def _average_pose(poses: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]):
    if len(poses) == 1:
        return poses[0]
    K = np.mean([p[0] for p in poses], axis=0)
    dist = np.mean([p[1] for p in poses], axis=0)
    R = Rotation.from_matrix(np.stack([p[2] for p in poses])).mean().as_matrix()
    t = np.mean([p[3] for p in poses], axis=0)
    return K, dist, R, t


def _pnp_camera(capture: Capture, images: dict[str, np.ndarray], cid: str, known: dict[int, np.ndarray],
                axis: np.ndarray, origin: np.ndarray, cache: dict[str, dict[int, np.ndarray]]):
    """Pose at turntable angle 0 of camera ``cid`` from its plate targets alone (all its views), or None.

    The targets are coplanar, so a pose and its mirror image through the plate explain them
    alike (IPPE gives both); the camera is the one above the plate."""
    obj, img = [], []
    views = [v for v in capture.views if v.camera == cid]
    for v in views:
        Rt, tt = _turntable(axis, origin, v.turntable_deg)
        found = cache.get(v.name)
        if found is None:
            found = cache[v.name] = detect_targets(images[v.name], capture.aruco_dictionary)
        for mid, uv in found.items():
            if mid in known:
                obj.append(known[mid] @ Rt.T + tt)  # where the camera sees the corners at angle 0
                img.append(uv)
    if len(obj) < 3:
        return None
    v = views[0]
    O = np.concatenate(obj).astype(np.float64)
    I = np.concatenate(img).astype(np.float64)
    keep = np.ones(len(O), bool)
    best = None
    for _ in range(3):
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(O[keep], I[keep], v.K, v.dist, flags=cv2.SOLVEPNP_IPPE)
        cands = []
        for rvec, tvec in zip(rvecs[:n], tvecs[:n]):
            R = cv2.Rodrigues(rvec)[0]
            if (-R.T @ tvec.ravel())[2] <= 0:
                continue  # the mirror image below the plate
            rvec, tvec = cv2.solvePnPRefineLM(O[keep], I[keep], v.K, v.dist, rvec, tvec)
            err = np.linalg.norm(_project(v.K, v.dist, cv2.Rodrigues(rvec)[0], tvec.ravel(), O) - I, axis=1)
            cands.append((float(np.median(err[keep])), rvec, tvec, err))
        if not cands:
            return None
        best = min(cands, key=lambda c: c[0])
        new = best[3] < max(3.0, 3 * best[0])
        if new.sum() < 8 or np.array_equal(new, keep):
            break
        keep = new
    if best is None or best[0] > 3.0:
        return None
    return v.K.copy(), v.dist.copy(), cv2.Rodrigues(best[1])[0], best[2].ravel()


def _check_views(views: list[View], images: dict[str, np.ndarray], known: dict[int, np.ndarray], dictionary: str,
                 cache: dict[str, dict[int, np.ndarray]]) -> dict[str, Any]:
    """Median target re-projection error of every placed view, px."""
    per_view = {}
    for v in views:
        found = cache.get(v.name)
        if found is None:
            found = detect_targets(images[v.name], dictionary)
        errs = [np.linalg.norm(v.project(known[m])[0] - uv, axis=1) for m, uv in found.items() if m in known]
        if errs:
            per_view[v.name] = float(np.median(np.concatenate(errs)))
    vals = np.array(list(per_view.values())) if per_view else np.array([np.nan])
    worst = sorted(per_view, key=per_view.get, reverse=True)[:3]
    return {"views": len(per_view), "median_px": round(float(np.median(vals)), 4), "max_px": round(float(np.max(vals)), 4),
            "worst": {n: round(per_view[n], 3) for n in worst}}


def views_from_report(capture: Capture, report: dict[str, Any]) -> list[View]:
    """The views of ``capture`` placed with the cameras of a `recover_views` report (``cameras``)."""
    axis, origin = _turntable_axis(capture)
    out = []
    for v in capture.views:
        c = report["cameras"].get(v.camera)
        if c is None:
            continue
        R0, t0 = np.asarray(c["R"], float), np.asarray(c["t"], float)
        Rt, tt = _turntable(axis, origin, v.turntable_deg)
        out.append(replace(v, K=np.asarray(c["K"], float), dist=np.asarray(c["dist"], float), R=R0 @ Rt, t=R0 @ tt + t0))
    return out
