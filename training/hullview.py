"""The top and bottom views of a product as the station's visual hull shows them.

The station reconstructs a product by carving the silhouettes of a ring of cameras
(`pipeline.reconstruct`): seen from above, every camera bounds the product by the wedge of rays
tangent to it (a vertical face's tangent planes through a camera are vertical whatever the
camera's elevation), and the hull's section is the intersection of those wedges. Where no camera
looks along a face, the wedges meet beyond it: a box's sides carry "tents" (the default rig's 24
cameras x 3 turntable positions: up to about 2.5 degrees between a face and the nearest tangent,
the ci rig's 24 views 7.5 degrees) that round and bulge its outline from above, the cue the
networks and the section cue read the boxes from. The training images of the exact meshes never
showed them, so a share of the training products (`dataset.HULL_SHARE`) has its top and bottom
silhouettes drawn as the hull of a random placement on a random rig preset would show them
(`outline`): the convex outline of the product from above cut by every ring camera's wedge, and
by the top camera's view (which keeps a handle's opening or a bay of the outline open: the
outline grown by the top camera's perspective over the product's height).

This is the hull's section where it is widest, from the cameras' positions alone: it leaves out
the elevated cameras' tilted tangent planes along the top and bottom edges (they cut the tents
near the top face) and the hull's effects on the front and side views (their widths, not their
shape: the tents are constant along a prism's height).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

RIGS = ("default", "ci")  # the rig presets a product's hull is drawn from, at random
TOP_CAMERA_MIN_ELEVATION = 80.0  # deg: a camera at least this steep is the top camera (no wedge)


@dataclass(frozen=True)
class HullOutline:
    """A product's outline from above as the hull shows it, in product-frame mm: the polygon
    (k, 2), and the top camera's centre (x, y) and perspective growth over the product's height
    (the top view's own silhouette is grown by `grow` about `top_xy` before the polygon is cut
    by it)."""

    polygon: np.ndarray
    top_xy: np.ndarray | None
    grow: float


@lru_cache(maxsize=None)
def rig_centres(name: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Camera centres (n, 3) of every view of rig preset `name` (rig frame, mm) but the top
    camera's, and the top camera's centre (None if the rig has none)."""
    from sim.rig import rig_preset

    C = np.array([-v.R.T @ v.t for v in rig_preset(name).views()], float)
    elev = np.degrees(np.arctan2(C[:, 2], np.hypot(C[:, 0], C[:, 1])))
    top = elev >= TOP_CAMERA_MIN_ELEVATION
    return C[~top], (C[top][0] if top.any() else None)


def _clip(poly: np.ndarray, n: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: the part of convex polygon `poly` (k, 2) where n . (x - c) >= 0."""
    s = (poly - c) @ n
    out = []
    k = len(poly)
    for i in range(k):
        j = (i + 1) % k
        if s[i] >= 0:
            out.append(poly[i])
        if (s[i] >= 0) != (s[j] >= 0):
            t = s[i] / (s[i] - s[j])
            out.append(poly[i] + t * (poly[j] - poly[i]))
    return np.asarray(out, float).reshape(-1, 2)


def visual_hull_2d(points: np.ndarray, cameras: np.ndarray) -> np.ndarray:
    """(k, 2) convex polygon: the intersection of the wedges from each camera position (m, 2)
    spanning `points` (n, 2) (the cameras outside their convex hull)."""
    import cv2

    P = cv2.convexHull(np.asarray(points, np.float32)).reshape(-1, 2).astype(float)
    c0 = P.mean(axis=0)
    ext = float(np.max(np.abs(P - c0))) * 4 + 1.0
    poly = c0 + ext * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    for c in np.asarray(cameras, float):
        d0 = c0 - c
        d0 /= np.linalg.norm(d0)
        v = P - c
        ang = np.arctan2(d0[0] * v[:, 1] - d0[1] * v[:, 0], v @ d0)
        lo, hi = float(ang.min()), float(ang.max())
        if hi - lo >= np.pi:  # a camera inside the outline: no wedge
            continue
        for a, sign in ((lo, 1.0), (hi, -1.0)):
            r = np.array([d0[0] * np.cos(a) - d0[1] * np.sin(a), d0[0] * np.sin(a) + d0[1] * np.cos(a)])
            n = sign * np.array([-r[1], r[0]])  # towards the wedge's inside
            poly = _clip(poly, n, c)
            if len(poly) < 3:
                return P
    return poly


def placement(rng: np.random.Generator) -> tuple[str, float, np.ndarray]:
    """A random rig preset, yaw (rad) and offset (mm) of the product frame on the plate, as the
    simulated rig places a product (`sim.rig.random_placement`: any yaw, near the centre)."""
    from sim.rig import random_placement

    rig = RIGS[int(rng.integers(len(RIGS)))]
    yaw_deg, dx, dy = random_placement(rng)
    return rig, float(np.radians(yaw_deg)), np.array([dx, dy])


def outline(vertices: np.ndarray, rig: str, yaw: float, offset: np.ndarray) -> HullOutline:
    """The hull's outline from above of a product-frame mesh's `vertices` (n, 3) whose frame
    stands on rig preset `rig` turned by `yaw` and moved by `offset` (mm)."""
    ring, top = rig_centres(rig)
    c, s = np.cos(yaw), np.sin(yaw)
    Rt = np.array([[c, s], [-s, c]])  # rig xy -> product xy (the inverse of the placement's turn)
    cams = (ring[:, :2] - offset) @ Rt.T
    V = np.asarray(vertices, float)
    poly = visual_hull_2d(V[:, :2], cams)
    if top is None:
        return HullOutline(poly, None, 1.0)
    height = float(V[:, 2].max() - V[:, 2].min())
    grow = float(top[2] / max(top[2] - height, 1e-3))
    return HullOutline(poly, (top[:2] - offset) @ Rt.T, grow)
