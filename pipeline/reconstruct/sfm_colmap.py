"""Structure from motion by pycolmap, for SfM mode: the views' images (and feature masks) in a
temporary folder, SIFT features with rig.json's intrinsics as starting values, matches joined
by the plate targets' corners, incremental mapping, and the registered views' poses in
OpenCV's convention (`register_views`).

pycolmap (a heavy dependency that only SfM mode needs) is passed in by the caller, which
imports it; nothing is written outside the temporary folder.
"""
from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from pipeline.errors import ReconstructionError
from pipeline.reconstruct.calibration import detect_targets
from pipeline.reconstruct.capture import Capture, View
from pipeline.reconstruct.sfm_poses import Pose

if TYPE_CHECKING:
    from pipeline.reconstruct.sfm import SfmConfig


@dataclass
class Registration:
    """What structure from motion registered (the largest model)."""

    registered: list[str]
    """The registered views' names."""
    poses: dict[str, Pose]
    """View name -> pose in the SfM frame (world -> camera, OpenCV pixel convention)."""
    reprojection_px: float
    """The model's mean reprojection error, px."""
    points: int
    """Its 3D points."""
    models: int
    """Models the mapping made."""


def register_views(pycolmap: Any, capture: Capture, images: dict[str, np.ndarray], masks: dict[str, np.ndarray] | None,
                   cfg: SfmConfig, timings: dict[str, float], sfm_views: list[View], names: list[str],
                   by_name: dict[str, View], known: dict[int, np.ndarray],
                   detections: dict[str, dict[int, np.ndarray]]) -> Registration:
    """Run pycolmap on ``sfm_views`` (``names``) in a temporary folder: features (``timings``
    ``extract``), matches (``match``), mapping (``map``). `ReconstructionError` when fewer than
    ``cfg.min_registered_fraction`` of the views register."""
    with tempfile.TemporaryDirectory(prefix="sfm-") as tmp:
        tmp = Path(tmp)
        db_path = tmp / "database.db"
        image_dir, rel, reader = _working_images(pycolmap, tmp, capture, images, masks, cfg, sfm_views)
        t0 = time.perf_counter()
        _extract_features(pycolmap, db_path, image_dir, reader, cfg, sfm_views, [rel[n] for n in names],
                          {rel[n]: by_name[n] for n in names})
        timings["extract"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        _match_features(pycolmap, db_path, tmp, cfg, {rel[n]: detections[n] for n in names}, set(known))
        timings["match"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        models = _map(pycolmap, db_path, image_dir, tmp, cfg)
        timings["map"] = time.perf_counter() - t0
        if not models:
            raise ReconstructionError(
                f"structure from motion registered none of the {len(names)} views of {capture.root} "
                f"({names[0]} ...): too few features match between the views"
            )
        rec = max(models.values(), key=lambda r: r.num_reg_images())
        registered = _registered_images(rec, rel, names, capture, cfg)
        reproj_px = float(rec.compute_mean_reprojection_error())
        n_points = int(rec.num_points3D())
        # Poses (world -> camera, OpenCV pixel convention) in the SfM frame.
        sfm_poses = {}
        for n, img in registered.items():
            cam = img.camera
            M = img.cam_from_world().matrix()
            sfm_poses[n] = (_K_opencv(cam), _dist(cam), M[:, :3].copy(), M[:, 3].copy())
        return Registration(registered=list(registered), poses=sfm_poses, reprojection_px=reproj_px, points=n_points,
                            models=len(models))


def _working_images(pycolmap: Any, tmp: Path, capture: Capture, images: dict[str, np.ndarray],
                    masks: dict[str, np.ndarray] | None, cfg: SfmConfig,
                    sfm_views: list[View]) -> tuple[Path, dict[str, str], Any]:
    """The folder pycolmap reads the images from (the capture's, or links and copies in
    ``tmp`` where the views lie in several folders or feature masks are used), each view's
    image name in it, and the reader options (with the feature masks' folder)."""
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
    return image_dir, rel, reader


def _extract_features(pycolmap: Any, db_path: Path, image_dir: Path, reader: Any, cfg: SfmConfig,
                      sfm_views: list[View], image_names: list[str], views: dict[str, View]) -> None:
    """SIFT features of ``image_names`` into the database, every image's camera starting
    from its rig.json intrinsics (``views``: image name -> view)."""
    ext = pycolmap.FeatureExtractionOptions()
    ext.max_image_size = cfg.max_image_size if cfg.max_image_size > 0 else -1
    ext.num_threads = cfg.threads
    ext.sift.max_num_features = cfg.max_features
    ext.sift.peak_threshold = cfg.peak_threshold
    side = max(max(v.width, v.height) for v in sfm_views)
    if cfg.max_image_size > 0:
        side = min(side, cfg.max_image_size)
    ext.sift.first_octave = -1 if side <= cfg.upsample_below else 0
    pycolmap.extract_features(db_path, image_dir, image_names=image_names,
                              camera_mode=pycolmap.CameraMode.PER_IMAGE, reader_options=reader,
                              extraction_options=ext, device=pycolmap.Device.cpu)
    _set_intrinsics(pycolmap, db_path, views)


def _match_features(pycolmap: Any, db_path: Path, tmp: Path, cfg: SfmConfig,
                    detections: dict[str, dict[int, np.ndarray]], known: set[int]) -> None:
    """The image pairs' matches (exhaustive or sequential), joined by the plate targets'
    corners (``cfg.target_tracks``; ``detections`` by image name) before they are verified."""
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
        pairs = _add_target_tracks(pycolmap, db_path, detections, known)
        pairs_path = tmp / "pairs.txt"
        pairs_path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
        pycolmap.verify_matches(db_path, pairs_path, options=vopt)


def _map(pycolmap: Any, db_path: Path, image_dir: Path, tmp: Path, cfg: SfmConfig) -> dict:
    """Incremental mapping (seeded; intrinsics held but for the focal lengths with
    ``cfg.refine_focal``): pycolmap's models."""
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
    return pycolmap.incremental_mapping(db_path, image_dir, tmp / "sparse", options=opts)


def _registered_images(rec: Any, rel: dict[str, str], names: list[str], capture: Capture, cfg: SfmConfig) -> dict[str, Any]:
    """View name -> pycolmap image of the views ``rec`` registered; `ReconstructionError` when
    they are too few."""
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
    return registered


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
