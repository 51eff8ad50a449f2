"""Clean plate: a view's product mask from its own image of the empty rig.

Every image is differenced against its own view of the empty rig, taken when the rig was
calibrated (`clean_plate_mask`): exposure matched per channel, colour difference against the
sensor noise at half resolution, plus a smoother difference for faces that differ from the
plate by only a few levels, kept by hysteresis; the boundary is then placed at full
resolution where a pixel is half product, half background (`edge_matting`). Cameras that
moved since calibration get their empty-rig image registered to the view first (plate
targets' homography, `register_background`).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from pipeline.reconstruct.calibration import detect_targets
from pipeline.reconstruct.limb import limb_growth
from pipeline.reconstruct.masks import BoundaryCoverage, fill_holes
from pipeline.reconstruct.matting import boundary_coverage, edge_matting

if TYPE_CHECKING:
    from pipeline.reconstruct.segment import SegmentConfig

LOW_CONTRAST_SIGMA = 2.0  # px at half resolution: the smoothing of the low-contrast difference


def clean_plate_mask(image: np.ndarray, background: np.ndarray, cfg: SegmentConfig, tolerance_px: int = 0) -> np.ndarray:
    """(h, w) bool product mask of one view from its empty-rig image (`clean_plate_matte`)."""
    return clean_plate_matte(image, background, cfg, tolerance_px, coverage=False)[0]


def clean_plate_matte(image: np.ndarray, background: np.ndarray, cfg: SegmentConfig, tolerance_px: int = 0,
                      coverage: bool = True) -> tuple[np.ndarray, BoundaryCoverage | None]:
    """(h, w) bool product mask of one view from its empty-rig image, and (``coverage``, and
    for an exactly aligned background only: ``tolerance_px`` 0) the product's share of its
    boundary pixels (`boundary_coverage`; None when not measured).

    Detection runs at half resolution: candidates are pixels whose smoothed colour
    difference stands out of the sensor noise; a candidate region counts when it holds
    pixels well above it (hysteresis) and is not a speck against the largest region. Then,
    at full resolution in the product's box only, holes are filled and the boundary is put
    where a pixel is half product, half background (`edge_matting`); with ``coverage``, the
    boundary pixels' shares are measured (`boundary_coverage`) and, with ``cfg.limb_fit``,
    corrected for a rounded product's dark limb (`limb_growth`).

    tolerance_px : for a background that was registered to the image (not exactly aligned),
        the difference is taken to the nearest in colour of the background's pixels within this
        many half-resolution pixels (`_shifted_difference`), so that the outlines of the plate
        targets do not count.
    """
    h, w = image.shape[:2]
    gain = _exposure_gain(image, background)
    d, t, cand = _candidates(image, background, gain, cfg, tolerance_px)
    regions = _product_regions(cand, d, t, cfg)
    if regions is None:
        return np.zeros((h, w), bool), None
    (Y0, Y1, X0, X1), full = _full_resolution(*regions, (h, w))
    bg = _at_gain(background[Y0:Y1, X0:X1], gain)
    pn = _pixel_noise(image[Y0:Y1, X0:X1], bg, full)
    full = edge_matting(image[Y0:Y1, X0:X1], full, bg, t, pixel_noise=pn)
    out = np.zeros((h, w), bool)
    out[Y0:Y1, X0:X1] = full
    cov = None
    if coverage and tolerance_px == 0 and full.any():
        cov = boundary_coverage(image[Y0:Y1, X0:X1], full, bg, t, pn)
        if cfg.limb_fit:
            full, cov = limb_growth(image[Y0:Y1, X0:X1], full, bg, t, cov)
            out[Y0:Y1, X0:X1] = full
        cov = cov.shifted(Y0, X0) if cov is not None else None
    return out, cov


def _candidates(image: np.ndarray, background: np.ndarray, gain: np.ndarray, cfg: SegmentConfig,
                tolerance_px: int) -> tuple[np.ndarray, float, np.ndarray]:
    """`clean_plate_matte`'s detection at half resolution: (the smoothed colour difference,
    its noise threshold, the (h/2, w/2) bool product candidates)."""
    h, w = image.shape[:2]
    si = cv2.resize(image, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    sb = cv2.resize(background, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    bgs = _at_gain(sb, gain)
    sf = si.astype(np.float32)
    if tolerance_px > 0:
        D = _shifted_difference(sf, bgs, tolerance_px)
    else:
        D = cv2.subtract(sf, bgs)
    d = _colour_norm(cv2.GaussianBlur(D, (0, 0), 0.8))
    t = _noise_threshold(d, cfg.noise_factor)
    # A second, smoother difference finds faces that differ from the background by only a
    # few levels (a grey side on a grey plate): its noise is several times lower.
    # Pixels already candidates are left out of its average (normalised convolution), so that
    # high-contrast edges do not bleed into it.
    quiet = (d <= t).astype(np.float32)
    den = cv2.GaussianBlur(quiet, (0, 0), LOW_CONTRAST_SIGMA)
    D_low = cv2.GaussianBlur(D * quiet[..., None], (0, 0), LOW_CONTRAST_SIGMA) / np.maximum(den, 1e-3)[..., None]
    d_low = _colour_norm(D_low)
    t_low = max(_noise_threshold(d_low, cfg.noise_factor), 1.5)
    cand = (d > t) | ((d_low > t_low) & (den > 0.5))
    return d, t, cand


def _product_regions(cand: np.ndarray, d: np.ndarray, t: float,
                     cfg: SegmentConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The candidate regions that count (hysteresis, no specks): (the half-resolution label
    image, the labels kept, the components' stats), or None when none does."""
    # (odd kernels only: OpenCV anchors an even kernel off centre, which shifts the result)
    weak = cv2.morphologyEx(cand.astype(np.uint8), cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(weak, connectivity=8)
    if n <= 1:
        return None
    strong = np.unique(lab[(d > cfg.strong_factor * t) & (lab > 0)])
    if strong.size == 0:
        return None
    areas = stats[strong, cv2.CC_STAT_AREA]
    keep = strong[areas >= max(8, cfg.min_area_fraction * areas.max())]
    return lab, keep, stats


def _full_resolution(lab: np.ndarray, keep: np.ndarray, stats: np.ndarray,
                     shape: tuple[int, int]) -> tuple[tuple[int, int, int, int], np.ndarray]:
    """The kept regions at full resolution in the product's box with a margin, holes filled:
    ((Y0, Y1, X0, X1) the box in the image, the box's bool mask)."""
    h, w = shape
    x0 = int(stats[keep, cv2.CC_STAT_LEFT].min())
    y0 = int(stats[keep, cv2.CC_STAT_TOP].min())
    x1 = int((stats[keep, cv2.CC_STAT_LEFT] + stats[keep, cv2.CC_STAT_WIDTH]).max())
    y1 = int((stats[keep, cv2.CC_STAT_TOP] + stats[keep, cv2.CC_STAT_HEIGHT]).max())
    pad = 12
    y0, y1, x0, x1 = max(0, y0 - pad), min(h // 2, y1 + pad), max(0, x0 - pad), min(w // 2, x1 + pad)
    sub = np.isin(lab[y0:y1, x0:x1], keep).astype(np.uint8)
    sub = cv2.morphologyEx(sub, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    Y0, Y1, X0, X1 = 2 * y0, min(h, 2 * y1), 2 * x0, min(w, 2 * x1)
    full = cv2.resize(sub, (X1 - X0, Y1 - Y0), interpolation=cv2.INTER_NEAREST) > 0
    return (Y0, Y1, X0, X1), fill_holes(full)


def register_background(image: np.ndarray, background: np.ndarray, dictionary: str | None) -> np.ndarray | None:
    """``background`` warped onto ``image`` by the homography of the plate targets both show,
    for a camera that moved since the rig was calibrated (a camera turned on its mount moves
    the whole view by a homography). None when fewer than two targets are found in both."""
    if not dictionary:
        return None
    a = detect_targets(image, dictionary)
    b = detect_targets(background, dictionary)
    common = sorted(set(a) & set(b))
    if len(common) < 2:
        return None
    src = np.concatenate([b[i] for i in common]).astype(np.float32)
    dst = np.concatenate([a[i] for i in common]).astype(np.float32)
    H, inliers = cv2.findHomography(src, dst, cv2.RANSAC, 2.0)
    if H is None or inliers.sum() < 8:
        return None
    h, w = image.shape[:2]
    return cv2.warpPerspective(background, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _pixel_noise(image: np.ndarray, background: np.ndarray, mask: np.ndarray) -> float:
    """Robust standard deviation (per channel and pixel) of ``image - background`` over the
    pixels of a box away from ``mask`` (dilated by 8 pixels)."""
    away = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=8) == 0
    D = (image.astype(np.float32) - background)[away]
    if D.shape[0] < 200:
        return 1.0
    D = D[:: max(1, D.shape[0] // 20000)]
    mad = np.median(np.abs(D - np.median(D, axis=0)), axis=0)
    return max(float(1.4826 * np.median(mad)), 0.5)


def _exposure_gain(image: np.ndarray, background: np.ndarray) -> np.ndarray:
    """(3,) per-channel ratio of ``image`` to ``background`` over the pixels where the two
    agree (the product covers a minority of the view): the exposure change since calibration."""
    I = image[::10, ::10].reshape(-1, 3).astype(np.float32)
    B = background[::10, ::10].reshape(-1, 3).astype(np.float32)
    ok = np.all(B > 24, axis=1) & np.all(B < 250, axis=1) & np.all(I < 250, axis=1)
    if ok.sum() < 100:
        return np.ones(3, np.float32)
    r = I[ok] / B[ok]
    med = np.median(r, axis=0)
    near = np.all(np.abs(r - med) < 0.1, axis=1)  # again, on the pixels near that first estimate
    return (np.median(r[near], axis=0) if near.sum() > 100 else med).astype(np.float32)


def _at_gain(image: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """(h, w, 3) float32 ``image`` with each channel scaled by ``gain``."""
    return cv2.multiply(image.astype(np.float32), tuple(float(x) for x in gain) + (0.0,))


def _colour_norm(D: np.ndarray) -> np.ndarray:
    """(h, w) Euclidean norm over the channels of an (h, w, 3) float32 difference."""
    return cv2.sqrt(cv2.transform(cv2.multiply(D, D), np.ones((1, 3), np.float32)))


def _noise_threshold(d: np.ndarray, factor: float) -> float:
    """Difference level above which a pixel is a product candidate: the background's median
    difference plus ``factor`` robust standard deviations (median absolute deviation)."""
    sample = d[::4, ::4].ravel()
    med = float(np.median(sample))
    mad = 1.4826 * float(np.median(np.abs(sample - med)))
    return max(med + factor * max(mad, 0.25), 3.0)


def _shifted_difference(image: np.ndarray, background: np.ndarray, r: int) -> np.ndarray:
    """(h, w, 3) ``image - background`` against the background shifted by up to ``r`` pixels
    each way, at each pixel the shift whose colour is nearest: a background a pixel off its
    image explains its own edges, but a product over a target's black and white is still
    far from both (a per-channel range over the window would take any colour between)."""
    h, w = image.shape[:2]
    pad = cv2.copyMakeBorder(background, r, r, r, r, cv2.BORDER_REPLICATE)
    ones = np.ones((1, 3), np.float32)
    best = best_n = None
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            D = cv2.subtract(image, pad[r + dy:r + dy + h, r + dx:r + dx + w])
            n = cv2.transform(cv2.multiply(D, D), ones)
            if best is None:
                best, best_n = D, n
            else:
                closer = cv2.compare(n, best_n, cv2.CMP_LT)
                cv2.copyTo(D, closer, best)
                cv2.min(n, best_n, best_n)
    return best
