"""Camera poses and the turntable in SfM mode: the cameras stand still while the plate turns,
so a camera's view at turntable angle ``a`` is its pose at angle 0 rotated by ``-a`` about the
turntable axis; the views of a `recover_views` report are placed so (`views_from_report`)."""
from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import ReconstructionError
from pipeline.reconstruct.capture import Capture, View
from rigformat import Turntable

Pose = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""A camera's (K, dist, R, t): OpenCV intrinsics and distortion, world -> camera rotation and
translation."""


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


def _average_pose(poses: list[Pose]) -> Pose:
    """One camera's poses averaged (K, distortion and t by their mean, R by the rotations' mean)."""
    if len(poses) == 1:
        return poses[0]
    K = np.mean([p[0] for p in poses], axis=0)
    dist = np.mean([p[1] for p in poses], axis=0)
    R = Rotation.from_matrix(np.stack([p[2] for p in poses])).mean().as_matrix()
    t = np.mean([p[3] for p in poses], axis=0)
    return K, dist, R, t


def camera_poses_at_zero(rig_poses: dict[str, Pose], by_name: dict[str, View], axis: np.ndarray,
                         origin: np.ndarray) -> dict[str, Pose]:
    """Every camera's pose at turntable angle 0 (camera id -> pose), averaged over its views'
    poses ``rig_poses`` (view name -> pose at the view's angle)."""
    per_cam: dict[str, list[Pose]] = {}
    for n, (K, dist, R, t) in rig_poses.items():
        v = by_name[n]
        Rt, tt = _turntable(axis, origin, v.turntable_deg)
        # x = R X + t = R0 (Rt X + tt) + t0: the pose at angle 0 is (R Rt^T, t - R Rt^T tt).
        R0 = R @ Rt.T
        per_cam.setdefault(v.camera, []).append((K, dist, R0, t - R0 @ tt))
    return {cid: _average_pose(ps) for cid, ps in per_cam.items()}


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
