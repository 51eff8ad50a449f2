"""The product frame: where a reconstructed product stands and which way it faces.

Vertical axis: the plate normal (rig +Z; the rig frame's plate top is z = 0). Yaw: the
principal axes of the footprint (the product's outline seen from above), long axis along
product X so the front view shows the width; for a footprint with no dominant axis (a circle)
the horizontal principal axes of the surface, when they have one (a tube whose crimp is no
wider than its round body: its outline from above is a circle, but the crimp end is flat, and
its plane must face the front view for the front and side views to show it); for a rectangular
footprint (a box), or where neither the footprint nor the surface has a dominant axis (a
square, a solid of revolution), the sides of its minimum-area rectangle. Sign: the third moment of the
surface along each horizontal axis picks which of the two opposite faces is the front, so
the same product at any angle on the plate gets the same front view. Origin: the centre of
the footprint's box in those axes, on the plate.
"""
from __future__ import annotations

import cv2
import numpy as np
import trimesh

from pipeline.views.raster import coverage

FOOTPRINT_MM_PER_PX = 0.25
ISOTROPY = 1.08  # footprint eigenvalue ratio below which the principal axes are unreliable
#: Share of its minimum-area rectangle above which a footprint is a rectangle (a box): its sides
#: give the axes (a box's principal axes tilt with its lid, print or bulges; its sides do not).
RECTANGULAR_FILL = 0.92
#: Ratio of the surface's horizontal second moments above which they give the yaw of a product
#: whose footprint has no dominant axis. A solid of revolution gives 1.00 (1.0-1.03 from a
#: reconstruction), the catalog's tubes with a circular outline from above 1.28-1.9.
SURFACE_ISOTROPY = 1.15


def footprint(mesh: trimesh.Trimesh, mm_per_px: float = FOOTPRINT_MM_PER_PX) -> tuple[np.ndarray, np.ndarray]:
    """(bool image of the outline seen from above, (2,) mm of pixel (0, 0)); image x = +X, y = +Y."""
    lo, hi = mesh.bounds
    o = lo[:2] - 2.0
    w, h = (np.ceil((hi[:2] - o + 2.0) / mm_per_px).astype(int) + 1)
    xy = (mesh.vertices[:, :2] - o) / mm_per_px
    return coverage(xy, mesh.faces, (h, w)), o


def _surface_axes(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """(eigenvalues ascending, eigenvectors) of the area-weighted horizontal second moments of
    the surface about its centroid (triangle centres)."""
    w = mesh.area_faces
    p = mesh.triangles_center[:, :2]
    d = p - (w @ p) / max(float(w.sum()), 1e-12)
    cov = np.einsum("n,ni,nj->ij", w, d, d) / max(float(w.sum()), 1e-12)
    return np.linalg.eigh(cov)


def product_pose(mesh_rig: trimesh.Trimesh) -> np.ndarray:
    """(4, 4) transform from the product frame to the rig frame for a rig-frame mesh (mm)."""
    fp, o = footprint(mesh_rig)
    ys, xs = np.nonzero(fp)
    if xs.size < 10:
        raise ValueError("the mesh has no footprint")
    P = np.stack([xs, ys], 1) * FOOTPRINT_MM_PER_PX + o
    c = P.mean(axis=0)
    cov = np.cov((P - c).T)
    evals, evecs = np.linalg.eigh(cov)
    cnts, _ = cv2.findContours(fp.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = np.vstack([cc.reshape(-1, 2) for cc in cnts]).astype(np.float32)
    (_, _), (rw, rh), ang = cv2.minAreaRect(pts)
    fill = float(fp.sum()) / max(rw * rh, 1.0)
    s_evals, s_evecs = _surface_axes(mesh_rig)
    if evals[1] > ISOTROPY * max(evals[0], 1e-9) and fill < RECTANGULAR_FILL:
        ax = evecs[:, 1]
    elif fill < RECTANGULAR_FILL and s_evals[1] > SURFACE_ISOTROPY * max(s_evals[0], 1e-9):
        ax = s_evecs[:, 1]
    else:  # a rectangular footprint (a box) or one with no dominant axis: the rectangle's sides
        a = np.radians(ang)
        ax = np.array([np.cos(a), np.sin(a)])
        if rh > rw:
            ax = np.array([-ax[1], ax[0]])
    x = ax / np.linalg.norm(ax)
    y = np.array([-x[1], x[0]])
    # Sign: area-weighted third moments of the surface along x and y (180 degrees flips both).
    tri = mesh_rig.triangles_center[:, :2] - c
    wts = mesh_rig.area_faces
    sx = np.sum(wts * (tri @ x) ** 3) / np.sum(wts)
    sy = np.sum(wts * (tri @ y) ** 3) / np.sum(wts)
    scale = np.sqrt(max(evals[1], 1e-9)) ** 3
    s = sx if abs(sx) >= abs(sy) else sy
    if abs(s) > 1e-3 * scale and s < 0:
        x, y = -x, -y
    # Origin: centre of the footprint's box in (x, y).
    u = (P - c) @ x
    v = (P - c) @ y
    centre = c + x * (u.min() + u.max()) / 2 + y * (v.min() + v.max()) / 2
    pose = np.eye(4)
    pose[:3, 0] = [x[0], x[1], 0.0]
    pose[:3, 1] = [y[0], y[1], 0.0]
    pose[:3, 2] = [0.0, 0.0, 1.0]
    pose[:2, 3] = centre
    return pose
