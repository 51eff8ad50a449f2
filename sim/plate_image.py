"""The plate top of the simulated rig as the cameras see it.

:func:`plate_texture` prints the plate's markers on its colour, seen from above;
:class:`PlateImage` keeps that texture as a pyramid of encoded, premultiplied albedo images and
warps it into a view through the plane-to-image homography. The plate is a flat matte plane
under everything, so :mod:`sim.render` composites the product pass over the warped plate
instead of shading the plate in the renderer.
"""
from __future__ import annotations

import math

import numpy as np

from sim.rig import ARUCO_CELLS, Plate

PLATE_TEXTURE_PX = 2048


def plate_texture(plate: Plate, size: int = PLATE_TEXTURE_PX) -> np.ndarray:
    """(size, size, 3) uint8 RGB image of the plate top seen from above (X right, Y up), the
    markers printed on white quiet zones; covers the plate's bounding square."""
    import cv2

    D = plate.diameter
    img = np.empty((size, size, 3), np.uint8)
    img[:] = np.array([int(round(255 * c)) for c in plate.colour], np.uint8)
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, plate.dictionary))
    cell_px = 40
    m_px = ARUCO_CELLS * cell_px

    def to_px(xy: np.ndarray) -> np.ndarray:  # rig mm -> texture pixel-centre coordinates
        return np.stack([(xy[:, 0] + D / 2) / D * size - 0.5, (D / 2 - xy[:, 1]) / D * size - 0.5], axis=1)

    for m in plate.markers:
        corners = m.corners[:, :2]
        centre = corners.mean(axis=0)
        zone = centre + (corners - centre) * (ARUCO_CELLS + 2) / ARUCO_CELLS
        cv2.fillConvexPoly(img, np.round(to_px(zone) * 16).astype(np.int32), (255, 255, 255), cv2.LINE_AA, 4)
        marker = cv2.aruco.generateImageMarker(dictionary, m.id, m_px, borderBits=1)
        src = np.array([[-0.5, -0.5], [m_px - 0.5, -0.5], [m_px - 0.5, m_px - 0.5], [-0.5, m_px - 0.5]], np.float32)
        H = cv2.getPerspectiveTransform(src, to_px(corners).astype(np.float32))
        warped = cv2.warpPerspective(marker, H, (size, size), flags=cv2.INTER_AREA, borderValue=255)
        inside = cv2.warpPerspective(np.full_like(marker, 255), H, (size, size), flags=cv2.INTER_LINEAR)
        a = inside.astype(np.float32)[..., None] / 255.0
        img[:] = (img * (1 - a) + warped[..., None].astype(np.float32) * a).round().astype(np.uint8)
    return img


class PlateImage:
    """The plate top as a pyramid of linear-light, premultiplied RGBA albedo images (the disc's
    alpha 1 inside, 0 outside), warped into each view through the plane-to-image homography.

    The plate is a flat matte plane below everything else in the scene, so every ray that hits
    it meets the product first if at all: compositing the product pass over the warped plate is
    exact, and it is far cheaper on a software rasteriser than shading the plate there."""

    def __init__(self, plate: Plate, size: int):
        import cv2

        self.diameter = plate.diameter
        srgb = plate_texture(plate, size).astype(np.float32) / 255.0
        lin = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
        # pyrender encodes with a pure power 1/2.2, so shading by a scalar irradiance E is a
        # scale by E^(1/2.2) of the encoded albedo: keep the encoded albedo, premultiplied
        enc = lin ** (1 / 2.2)
        c = (np.arange(size) + 0.5) / size * 2.0 - 1.0
        r = np.hypot(c[None, :], c[:, None]) * (size / 2.0)
        alpha = np.clip(size / 2.0 - r + 0.5, 0.0, 1.0).astype(np.float32)
        self.rgb = [np.clip(np.rint(enc * alpha[..., None] * 255.0), 0, 255).astype(np.uint8)]
        self.cover = [np.clip(np.rint(alpha * 255.0), 0, 255).astype(np.uint8)]
        while self.rgb[-1].shape[0] > 128:  # box-filter halving keeps texel centres aligned
            half = self.rgb[-1].shape[0] // 2
            self.rgb.append(cv2.resize(self.rgb[-1], (half, half), interpolation=cv2.INTER_AREA))
            self.cover.append(cv2.resize(self.cover[-1], (half, half), interpolation=cv2.INTER_AREA))

    def warp(self, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int) -> np.ndarray:
        """The plate in that view: (height, width, 3) uint8 albedo as pyrender encodes colour
        (a power 1/2.2 of linear) premultiplied by coverage, and (height, width) uint8 coverage."""
        import cv2

        D = self.diameter
        G = K @ np.column_stack([R[:, 0], R[:, 1], t])  # plate (x, y, 1) -> image
        hom = []
        for lvl in self.rgb:
            n = lvl.shape[0]
            S = np.array([[D / n, 0.0, D / (2 * n) - D / 2], [0.0, -D / n, D / 2 - D / (2 * n)], [0.0, 0.0, 1.0]])
            hom.append(G @ S)
        # pick the level whose texels are about one pixel at the plate centre (geometric mean
        # of the two directions): finer ones alias, coarser ones blur
        H0 = hom[0]
        c = self.rgb[0].shape[0] / 2.0
        p = np.array([[c, c, 1.0], [c + 1, c, 1.0], [c, c + 1, 1.0]]) @ H0.T
        p = p[:, :2] / p[:, 2:]
        px_per_texel = math.sqrt(np.linalg.norm(p[1] - p[0]) * np.linalg.norm(p[2] - p[0]))
        k = int(np.clip(math.floor(math.log2(max(1.0 / max(px_per_texel, 1e-9), 1.0))), 0, len(self.rgb) - 1))
        kw = dict(flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return (cv2.warpPerspective(self.rgb[k], hom[k], (width, height), **kw),
                cv2.warpPerspective(self.cover[k], hom[k], (width, height), **kw))


def plate_key(plate: Plate) -> tuple:
    """What identifies a plate's image: its size, colours and printed markers."""
    return (plate.diameter, plate.colour, plate.dictionary, plate.marker_size,
            tuple((m.id, m.corners.round(6).tobytes()) for m in plate.markers))

