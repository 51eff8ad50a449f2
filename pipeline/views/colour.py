"""Colour orthophotos: an orthographic view's visible surface coloured from the capture images."""
from __future__ import annotations

import cv2
import numpy as np

from pipeline.views.ortho import OrthoView


def best_capture_view(ov: OrthoView, pose: np.ndarray, capture_views: list, centre_rig: np.ndarray):
    """The capture view that looks most nearly along this view's direction at the product."""
    look_rig = pose[:3, :3] @ ov.look
    best, score = None, -np.inf
    for cv_ in capture_views:
        d = centre_rig - cv_.centre
        d = d / np.linalg.norm(d)
        s = float(d @ look_rig)
        if s > score:
            best, score = cv_, s
    return best


def colour_orthophoto(ov: OrthoView, pose: np.ndarray, capture_views: list, images) -> np.ndarray:
    """(h, w, 3) uint8 RGB: each visible surface point coloured from the capture view that
    looks most nearly along this view's direction (white where empty). ``images`` maps a
    capture view's name to its RGB image (a dict, or a callable reading it on demand)."""
    P, ij = ov.points()
    out = np.full(ov.silhouette.shape + (3,), 255, np.uint8)
    if len(P) == 0 or not capture_views:
        return out
    X = P @ pose[:3, :3].T + pose[:3, 3]
    best = best_capture_view(ov, pose, capture_views, X.mean(axis=0))
    uv, _ = best.project(X)
    img = images(best) if callable(images) else images[best.name]
    n = len(uv)
    cols = 4096
    rows = -(-n // cols)
    m = np.full((rows * cols, 2), -1.0e6, np.float32)
    m[:n] = np.nan_to_num(uv, nan=-1.0e6)
    col = cv2.remap(img, m.reshape(rows, cols, 2), None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=(255, 255, 255))
    out[ij[:, 0], ij[:, 1]] = col.reshape(-1, 3)[:n]
    return out
