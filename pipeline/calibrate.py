"""Rig calibration from a capture of the plate's coded targets.

The plate's ArUco targets are known in the rig frame (rig.json ``plate.targets``); every
view of a camera sees them at its turntable angle, so the views of one camera are views of
a known planar target in several poses. `cv2.calibrateCamera` estimates the camera's
intrinsics and distortion (starting from rig.json's), and each view's pose composed with
the turntable rotation undone gives the camera's pose at turntable angle 0; the poses of a
camera's views are averaged. Used by ``station rig calibrate``.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.errors import CaptureFolderError
from pipeline.reconstruct.calibration import detect_targets
from pipeline.reconstruct.capture import load_capture
from rigformat import write_rig


def _rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _mean_rotation(Rs: list[np.ndarray]) -> np.ndarray:
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R


def calibrate_rig(capture_dir: Path, out: Path, min_markers: int = 4, keep_background: bool = True) -> dict[str, Any]:
    """Estimate every camera's K, distortion and pose from the plate targets; write ``out`` (rig.json).

    With ``keep_background`` the capture's images (the empty plate, every view) are kept as the
    rig's empty-rig images in ``background/`` beside ``out``: captures taken with this
    calibration carry a copy and the segmentation differences against them.

    ``capture_dir`` holds images/ and a rig.json whose plate targets are right (camera values
    there are the starting guess). Returns per camera the re-projection RMS (px), views and
    targets used. Raises `CaptureFolderError` when a camera sees too few targets.
    """
    cap = load_capture(Path(capture_dir))
    if not cap.markers or not cap.aruco_dictionary:
        raise CaptureFolderError(f"{cap.root / 'rig.json'} lists no plate targets to calibrate against")
    known = {m["id"]: m["corners"].astype(np.float32) for m in cap.markers}
    report: dict[str, Any] = {}
    by_cam: dict[str, list] = {}
    for v in cap.views:
        by_cam.setdefault(v.camera, []).append(v)
    cameras = []
    for cam in cap.rig.cameras:
        cid = cam.id
        obj, img, used = [], [], []
        for v in by_cam.get(cid, []):
            found = detect_targets(v.read_image(), cap.aruco_dictionary)
            ids = [i for i in found if i in known]
            if len(ids) < min_markers:
                continue
            obj.append(np.concatenate([known[i] for i in ids]).astype(np.float32))
            img.append(np.concatenate([found[i] for i in ids]).astype(np.float32))
            used.append(v)
        if not used:
            raise CaptureFolderError(f"camera {cid} sees fewer than {min_markers} plate targets in every view: cannot calibrate it")
        K0 = cam.K.copy()
        d0 = cam.dist.copy()
        flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3
        if len(used) < 3:  # one plane pose: keep the principal point and aspect, fit focal and k1, k2
            flags |= cv2.CALIB_FIX_PRINCIPAL_POINT | cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_ZERO_TANGENT_DIST
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, (cam.width, cam.height), K0.copy(), d0.copy(), flags=flags)
        Rs, ts = [], []
        for v, rv, tv in zip(used, rvecs, tvecs):
            Rv, _ = cv2.Rodrigues(rv)
            Rs.append(Rv @ _rz(-v.turntable_deg))  # the camera at turntable angle 0
            ts.append(tv.ravel())
        R = _mean_rotation(Rs)
        t = np.mean(ts, axis=0)
        cameras.append(replace(cam, K=K, dist=dist.ravel()[:5], R=R, t=t))
        report[cid] = {"rms_px": round(float(rms), 4), "views": len(used), "targets": int(sum(len(o) for o in obj) // 4)}
    cams = {c.id: c for c in cameras}
    views = tuple(replace(v, R=cams[v.camera].R @ _rz(v.turntable_deg), t=cams[v.camera].t.copy())
                  for v in cap.rig.views)
    out = Path(out)
    write_rig(out, replace(cap.rig, cameras=tuple(cameras), views=views))
    result: dict[str, Any] = {"out": str(out), "cameras": report}
    if keep_background:
        import shutil

        from pipeline.reconstruct.capture import BACKGROUND_DIR

        bg = out.parent / BACKGROUND_DIR
        tmp = out.parent / f".{BACKGROUND_DIR}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        for v in cap.views:
            shutil.copyfile(v.image_path, tmp / f"{v.name}.png")
        shutil.rmtree(bg, ignore_errors=True)
        tmp.rename(bg)
        result["background"] = str(bg)
    return result
