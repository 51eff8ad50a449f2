"""Product masks: their holes filled, their specks dropped, and the product's share of their
boundary pixels (`BoundaryCoverage`), as the segmentations make and the carving reads them."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class BoundaryCoverage:
    """The product's share of the pixels along a mask's boundary, where the image decides it
    (`edge_matting`): image rows, columns, and shares in [0, 1]. A share is at least 0.5 on
    the mask's side of the boundary and at most 0.5 outside it, so the mask stays
    ``share > 0.5`` there; pixels not listed are 0 or 1 as the mask says."""

    rows: np.ndarray
    cols: np.ndarray
    share: np.ndarray

    def shifted(self, dy: int, dx: int) -> "BoundaryCoverage":
        return BoundaryCoverage(self.rows + dy, self.cols + dx, self.share)


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """``mask`` (bool) with its holes filled: the background not 4-connected to the border
    (what `scipy.ndimage.binary_fill_holes` gives, by a flood fill, several times faster)."""
    h, w = mask.shape
    m = np.zeros((h + 2, w + 2), np.uint8)
    m[1:-1, 1:-1] = mask
    cv2.floodFill(m, None, (0, 0), 2, flags=4)
    return m[1:-1, 1:-1] != 2


def _clean(mask: np.ndarray, min_fraction: float) -> np.ndarray:
    """``mask`` (bool) without its specks: the 8-connected components smaller than
    ``min_fraction`` of the largest (or than 20 pixels) dropped."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask.astype(bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(areas >= max(20, min_fraction * areas.max())) + 1
    return np.isin(lab, keep)
