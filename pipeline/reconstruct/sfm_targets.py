"""The plate's coded targets in SfM mode: their corners triangulated with the recovered poses
and fitted to the printed layout by a similarity (the metric scale and the rig frame,
`fit_plate_frame`), registered views they contradict rejected, cameras placed from them alone
(`pnp_camera`), and every placed view checked by them (`check_views`)."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from skimage.transform import SimilarityTransform

from pipeline.errors import ReconstructionError
from pipeline.reconstruct.calibration import detect_targets
from pipeline.reconstruct.capture import Capture, View
from pipeline.reconstruct.sfm_poses import Pose, _turntable

if TYPE_CHECKING:
    from pipeline.reconstruct.sfm import SfmConfig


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


def fit_plate_frame(poses: dict[str, tuple], detections: dict[str, dict[int, np.ndarray]], known: dict[int, np.ndarray],
                    marker_size: float | None, cfg: SfmConfig) -> dict[str, Any]:
    """Triangulate the plate targets' corners in the SfM frame; similarity onto the printed layout.

    Returns the similarity (``scale``, ``rotation``, ``translation``: SfM frame -> rig frame)
    and its ``report``; `ReconstructionError` when too few targets triangulate or the fit's
    corner residual is too large."""
    src, tgt, ids = _triangulated_markers(poses, detections, known)
    if len(ids) < cfg.min_targets:
        raise ReconstructionError(
            f"only {len(ids)} plate target(s) (ids {ids}) were found in two or more registered views; at least "
            f"{cfg.min_targets} of the {len(known)} printed on the plate are needed for the metric frame "
            "(are the targets covered or out of view?)"
        )
    S, D = np.concatenate(src), np.concatenate(tgt)
    M, keep = _fit_similarity(S, D, len(ids), cfg.min_targets)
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
    edge_err = _edge_errors_pct(fitted, marker_size)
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


def _triangulated_markers(poses: dict[str, tuple], detections: dict[str, dict[int, np.ndarray]],
                          known: dict[int, np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray], list[int]]:
    """The printed targets seen in two or more views whose four corners all triangulate
    (`_triangulate_corner`): their (4, 3) corners in the SfM frame, printed corners, ids."""
    seen: dict[int, list[str]] = {}
    for n, found in detections.items():
        for mid in found:
            if mid in known:
                seen.setdefault(mid, []).append(n)
    src, tgt, ids = [], [], []
    for mid, vs in sorted(seen.items()):
        if len(vs) < 2:
            continue
        corners = [_triangulate_corner([(poses[n], detections[n][mid][c]) for n in vs]) for c in range(4)]
        if all(c is not None for c in corners):
            src.append(np.array(corners))
            tgt.append(known[mid])
            ids.append(mid)
    return src, tgt, ids


def _triangulate_corner(obs: list[tuple[tuple, np.ndarray]]) -> np.ndarray | None:
    """One target corner from its (pose, pixel) observations: triangulated, the worst
    observation dropped while any is 2 px or more off (down to two); None when still off."""
    while True:  # triangulate; drop the worst observation while any is more than 2 px off
        P = [np.column_stack([R, t]) for (_, _, R, t), _ in obs]
        rays = [_undistorted_rays(uv, K, d)[0] for (K, d, _, _), uv in obs]
        X = _triangulate(P, rays)
        err = np.array([float(np.linalg.norm(_project(K, d, R, t, X)[0] - uv)) for (K, d, R, t), uv in obs])
        if err.max() < 2.0 or len(obs) <= 2:
            break
        obs.pop(int(np.argmax(err)))
    return X if err.max() < 2.0 else None


def _fit_similarity(S: np.ndarray, D: np.ndarray, n_markers: int, min_targets: int) -> tuple[np.ndarray, np.ndarray]:
    """The similarity of the triangulated corners ``S`` onto the printed ones ``D`` (four per
    marker), refit up to three times without the markers more than 3 times the median residual
    (and 0.5 mm) off: ((3, 4) matrix, bool per marker kept)."""
    keep = np.ones(n_markers, bool)
    for _ in range(3):
        sim = SimilarityTransform.from_estimate(S[np.repeat(keep, 4)], D[np.repeat(keep, 4)])
        if not sim:
            raise ReconstructionError("the plate targets' corners are degenerate (all on one line?): no similarity fits them")
        M = np.asarray(sim.params)[:3]
        res = np.linalg.norm(S @ M[:, :3].T + M[:, 3] - D, axis=1).reshape(-1, 4).max(axis=1)
        med = float(np.median(res[keep]))
        new = res <= max(3.0 * med, 0.5)
        if new.sum() < min_targets or np.array_equal(new, keep):
            break
        keep = new
    return M, keep


def _edge_errors_pct(fitted: np.ndarray, marker_size: float | None) -> np.ndarray:
    """The fitted markers' edge lengths against the printed size, % (NaN without a size)."""
    edges = []
    if marker_size:
        for q in fitted.reshape(-1, 4, 3):
            edges += [float(np.linalg.norm(q[(i + 1) % 4] - q[i])) for i in range(4)]
    return (np.asarray(edges) / float(marker_size) - 1.0) * 100 if edges else np.array([np.nan])


def reject_views(rig_poses: dict[str, Pose], detections: dict[str, dict[int, np.ndarray]], known: dict[int, np.ndarray],
                 max_view_target_px: float) -> dict[str, dict]:
    """The registered views (view name -> rig-frame pose) below the plate or whose targets
    re-project farther than ``max_view_target_px`` (median), taken out of ``rig_poses``;
    returns them with their camera's height and median error.

    A view that registered on (near-)planar structure seen edge-on can come out mirrored
    through the plate (below it, same image of the targets) or otherwise off."""
    rejected = {}
    for n, (K, dist, R, t) in rig_poses.items():
        z = float((-R.T @ t)[2])
        errs = [np.linalg.norm(_project(K, dist, R, t, known[m]) - uv, axis=1) for m, uv in detections[n].items() if m in known]
        med = float(np.median(np.concatenate(errs))) if len(errs) >= 2 else None
        if z <= 0 or (med is not None and med > max_view_target_px):
            rejected[n] = {"centre_z_mm": round(z, 1), "targets_median_px": None if med is None else round(med, 2)}
    for n in rejected:
        del rig_poses[n]
    return rejected


def pnp_camera(capture: Capture, images: dict[str, np.ndarray], cid: str, known: dict[int, np.ndarray],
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


def check_views(views: list[View], images: dict[str, np.ndarray], known: dict[int, np.ndarray], dictionary: str,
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
