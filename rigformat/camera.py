"""The camera model of ``rig.json``: OpenCV pinhole projection with ``k1, k2, p1, p2, k3``
distortion and ``x_cam = R @ X + t`` (millimetres, rig frame)."""
from __future__ import annotations

import numpy as np


def project(X: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) rig-frame points -> ((n, 2) pixel coordinates, (n,) depth in mm) through the
    OpenCV camera ``K``, ``dist`` (k1, k2, p1, p2, k3), ``R``, ``t``. Points behind the camera
    get NaN pixels."""
    Xc = np.asarray(X, dtype=np.float64).reshape(-1, 3) @ R.T + t
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = Xc[:, 0] / z
        y = Xc[:, 1] / z
    k1, k2, p1, p2, k3 = (list(dist) + [0.0] * 5)[:5]
    if k1 or k2 or p1 or p2 or k3:
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x, y = xd, yd
    uv = np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=1)
    uv[z <= 1e-9] = np.nan
    return uv, z


class Pinhole:
    """An OpenCV pinhole camera over the attributes ``K`` (3, 3), ``dist`` (5,), ``R`` (3, 3)
    and ``t`` (3,) of the class that takes it in: a rig's `Camera` (at turntable angle 0), or
    one view of a capture (at that view's angle)."""

    @property
    def centre(self) -> np.ndarray:
        """(3,) camera centre in the rig frame, mm."""
        return -self.R.T @ self.t

    def to_camera(self, X: np.ndarray) -> np.ndarray:
        """(n, 3) rig-frame points -> (n, 3) camera-frame points."""
        return X @ self.R.T + self.t

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) rig-frame points -> ((n, 2) pixel coordinates, (n,) depth in mm); see `project`."""
        return project(X, self.K, self.dist, self.R, self.t)
