"""Calibration check: the plate's coded targets re-projected through the rig calibration.

Every view's ArUco targets are detected and matched by id to their known rig-frame corners;
the distance between detected and projected corners, per camera (median over its views),
says whether the camera is where rig.json says. A camera moved by a degree or two is off
by tens of pixels; a calibrated one by a fraction of a pixel.
"""
from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from pipeline.reconstruct.capture import Capture


def detect_targets(image: np.ndarray, dictionary: str) -> dict[int, np.ndarray]:
    """ArUco marker id -> (4, 2) detected corners (pixels) in an RGB image."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(d, params)
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    corners, ids, _ = det.detectMarkers(gray)
    if ids is None:
        return {}
    return {int(i): c.reshape(4, 2).astype(np.float64) for i, c in zip(ids.ravel(), corners)}


def check_calibration(
    capture: Capture, images: dict[str, np.ndarray], tolerance_px: float = 3.0, min_markers: int = 2,
    views_per_camera: int = 2,
) -> dict[str, Any]:
    """Re-project the plate targets; per-camera median error and the cameras that moved.

    A camera is checked in ``views_per_camera`` of its views (its first and last turntable
    positions; 0: all of them): a camera moves, not a view.

    Returns ``{"cameras": {id: {"median_px", "views", "markers"}}, "moved": [ids], "checked": bool}``;
    ``checked`` is False when the capture has no targets to check against.
    """
    if not capture.markers or not capture.aruco_dictionary:
        return {"checked": False, "cameras": {}, "moved": [], "reason": "rig.json lists no plate targets"}
    known = {m["id"]: m["corners"] for m in capture.markers}
    per_cam: dict[str, list[float]] = {}
    counts: dict[str, int] = {}
    by_cam: dict[str, list] = {}
    for v in capture.views:
        by_cam.setdefault(v.camera, []).append(v)
    checked = []
    for vs in by_cam.values():
        vs = sorted(vs, key=lambda v: v.turntable_deg)
        if views_per_camera and len(vs) > views_per_camera:
            idx = np.round(np.linspace(0, len(vs) - 1, views_per_camera)).astype(int)
            vs = [vs[i] for i in idx]
        checked += vs
    from concurrent.futures import ThreadPoolExecutor

    # Detection runs in OpenCV, which releases the interpreter lock: two views at a time.
    with ThreadPoolExecutor(max_workers=2) as pool:
        detections = list(pool.map(lambda v: detect_targets(images[v.name], capture.aruco_dictionary), checked))
    for v, found in zip(checked, detections):
        errs = []
        for mid, uv in found.items():
            if mid not in known:
                continue
            proj, z = v.project(known[mid])
            if not np.all(z > 0):
                continue
            errs.append(np.linalg.norm(proj - uv, axis=1))
        counts[v.camera] = counts.get(v.camera, 0) + len(errs)
        if len(errs) >= min_markers:
            per_cam.setdefault(v.camera, []).append(float(np.median(np.concatenate(errs))))
    cams: dict[str, dict[str, Any]] = {}
    moved = []
    for cid in sorted({v.camera for v in capture.views}):
        errs = per_cam.get(cid, [])
        med = float(np.median(errs)) if errs else None
        cams[cid] = {"median_px": None if med is None else round(med, 3), "views": len(errs), "markers": counts.get(cid, 0)}
        if med is not None and med > tolerance_px:
            moved.append(cid)
    return {"checked": True, "cameras": cams, "moved": moved, "tolerance_px": tolerance_px}
