"""The boundary of a clean-plate mask put where a pixel is half product, half background
(`edge_matting`), with the background known exactly, and the product's share of the pixels
either side of it (`boundary_coverage`)."""
from __future__ import annotations

import cv2
import numpy as np

from pipeline.reconstruct.masks import BoundaryCoverage, _clean, fill_holes

RESIDUAL_SIGMA = 1.0  # px: smoothing of the difference for the residual test of `edge_matting`
RESIDUAL_FACTOR = 4.0  # residual test threshold, smoothed noise levels
PEEL_ROUNDS = 3  # rounds of `edge_matting`'s test of the coarse interior the new boundary reaches
PEEL_ALPHA = 0.5  # and the share of the product colour below which such a pixel is taken off


def edge_matting(image: np.ndarray, mask: np.ndarray, background: np.ndarray, noise: float,
                 band_px: int = 3, pixel_noise: float | None = None, peel_rounds: int = PEEL_ROUNDS,
                 rim_test: bool = True) -> np.ndarray:
    """Put the boundary of a coarse ``mask`` where a pixel is half product, half background,
    with the background known exactly (clean plate).

    Each pixel within ``band_px`` of the coarse boundary is modelled as ``a F + (1 - a) B``:
    B the background at that pixel, F the colour of the nearest product pixel at least
    ``band_px`` inside the mask (the nearest one, not a local mean, so that printed labels
    and stripes give their own colour), ``a`` the projection of ``I - B`` on ``F - B``. The
    pixel is product where ``a > 0.5``; where F and B differ by less than a few noise levels
    the coarse decision stays.

    The coarse mask can reach further out than the band: it fills a concave corner (under a
    bottle's cap) deeper than ``band_px``. So the pixels of the coarse interior that the new
    boundary reaches are tested in turn against the new mask's interior colours, and dropped
    when they are background, for up to ``peel_rounds`` rounds. Last (``rim_test``), the
    pixels just outside the new boundary are tested against the colour one pixel inside it,
    and join the product where they are more than half of it.
    """
    m8 = mask.astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    inner = cv2.erode(m8, k, iterations=band_px)
    if not inner.any():
        inner = cv2.erode(m8, k, iterations=1)
        if not inner.any():
            return mask
    band = (cv2.dilate(m8, k, iterations=band_px) > 0) & (inner == 0)
    I = image.astype(np.float32)
    Fs = cv2.GaussianBlur(I, (0, 0), 0.7)
    Ds = cv2.GaussianBlur(I - background, (0, 0), RESIDUAL_SIGMA) if pixel_noise is not None else None
    by, bx = np.nonzero(band)
    good, prod, _ = _matte(I, Fs, Ds, background, noise, pixel_noise, inner, by, bx)
    out = mask.copy()
    out[by[good], bx[good]] = prod[good]
    untested = inner.astype(bool)
    h, w = mask.shape
    for _ in range(peel_rounds):
        o8 = out.astype(np.uint8)
        ey, ex = np.nonzero(untested & out & (cv2.erode(o8, k) == 0))
        if ey.size == 0:
            break
        # in the window of those pixels only (their nearest interior pixel is a few px away)
        r = 2 * band_px + 4
        y0, y1, x0, x1 = max(ey.min() - r, 0), min(ey.max() + r + 1, h), max(ex.min() - r, 0), min(ex.max() + r + 1, w)
        inside = cv2.erode(o8[y0:y1, x0:x1], k, iterations=band_px)
        if not inside.any():
            break
        g, p, a = _matte(I[y0:y1, x0:x1], Fs[y0:y1, x0:x1], None if Ds is None else Ds[y0:y1, x0:x1],
                         background[y0:y1, x0:x1], noise, pixel_noise, inside, ey - y0, ex - x0)
        untested[ey, ex] = False
        drop = g & ~p & (a < PEEL_ALPHA)
        if not drop.any():
            break
        out[ey[drop], ex[drop]] = False
    if rim_test:
        # The pixels just outside the new boundary, once more against the colour of the product
        # nearest them (one pixel inside the new mask, not three inside the coarse one): a
        # light rim next to a dark print reads as half background against the print's colour.
        o8 = out.astype(np.uint8)
        near_in = cv2.erode(o8, k)
        if near_in.any():
            oy, ox = np.nonzero((cv2.dilate(o8, k) > 0) & (o8 == 0))
            g, _, a = _matte(I, Fs, Ds, background, noise, pixel_noise, near_in, oy, ox)
            grow = g & (a > 0.5)
            out[oy[grow], ox[grow]] = True
    out = _clean(out, 0.02)
    return fill_holes(out)


COVERAGE_INNER_PX = 1  # `boundary_coverage`: the product colour from the nearest pixel this far inside
COVERAGE_SNAP = 0.15  # and shares within this of 0 or 1 are taken as 0 or 1


def boundary_coverage(image: np.ndarray, mask: np.ndarray, background: np.ndarray, noise: float,
                      pixel_noise: float | None = None) -> BoundaryCoverage | None:
    """The product's share of each pixel on either side of ``mask``'s boundary (the final mask
    of `edge_matting`, same box), from the same blend model: ``a`` of ``I = a F + (1 - a) B``,
    F the colour of the nearest pixel ``COVERAGE_INNER_PX`` inside the mask (nearer than the
    matting's own 3 px: a rounded product's limb darkens towards its outline, and a colour from
    further in reads its edge pixels as partly background). Shares are kept on their pixel's
    side of the mask (at least 0.5 inside, at most 0.5 outside) and snapped to 0 or 1 within
    ``COVERAGE_SNAP``; pixels the blend cannot decide (F too close to B) or that the residual
    test kept as product are left out (their mask value stands). None when the mask has no
    interior."""
    m8 = mask.astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    inner = cv2.erode(m8, k, iterations=COVERAGE_INNER_PX)
    if not inner.any():
        return None
    ring = (cv2.dilate(m8, k) > 0) & (cv2.erode(m8, k) == 0)
    by, bx = np.nonzero(ring)
    I = image.astype(np.float32)
    Fs = cv2.GaussianBlur(I, (0, 0), 0.7)
    Ds = cv2.GaussianBlur(I - background, (0, 0), RESIDUAL_SIGMA) if pixel_noise is not None else None
    good, prod, a = _matte(I, Fs, Ds, background, noise, pixel_noise, inner, by, bx)
    use = good & ~(prod & (a <= 0.5))  # a pixel the residual test alone calls product keeps its 1
    share = np.clip(a[use], 0.0, 1.0).astype(np.float32)
    share[share < COVERAGE_SNAP] = 0.0
    share[share > 1.0 - COVERAGE_SNAP] = 1.0
    side = mask[by[use], bx[use]]
    share = np.where(side, np.maximum(share, 0.5), np.minimum(share, 0.5)).astype(np.float32)
    return BoundaryCoverage(by[use].astype(np.int32), bx[use].astype(np.int32), share)


def _matte(I: np.ndarray, Fs: np.ndarray, Ds: np.ndarray | None, background: np.ndarray, noise: float,
           pixel_noise: float | None, inner: np.ndarray, by: np.ndarray, bx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`edge_matting`'s decision for the pixels ``(by, bx)`` against the colours ``Fs`` (the
    image smoothed by 0.7 px) of their nearest pixels of ``inner``: (decidable, product, the
    share ``a`` of F in each)."""
    # Nearest inner pixel of every pixel: labels of the zero pixels of (1 - inner), scan order.
    _, labels = cv2.distanceTransformWithLabels(1 - inner, cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL)
    ys, xs = np.nonzero(inner == 1)  # scan order, as the labels count them
    lab = labels[by, bx] - 1
    F = Fs[ys[lab], xs[lab]]
    B = background[by, bx]
    FB = F - B
    n2 = np.einsum("ij,ij->i", FB, FB)
    good = n2 > (3.0 * noise) ** 2
    a = np.einsum("ij,ij->i", I[by, bx] - B, FB) / np.maximum(n2, 1e-6)
    prod = a > 0.5
    if pixel_noise is not None and Ds is not None:
        # A pixel whose colour is neither the background nor a blend of it with the inner
        # colour F is product too: a low-contrast rim next to a bright print (F from the
        # print would call it background). Tested on the difference smoothed by a pixel.
        D = Ds[by, bx]
        As = np.clip(np.einsum("ij,ij->i", D, FB) / np.maximum(n2, 1e-6), 0.0, 1.0)
        res = np.linalg.norm(D - As[:, None] * FB, axis=1)
        sigma_s = pixel_noise / (2.0 * np.sqrt(np.pi) * RESIDUAL_SIGMA)
        prod |= res > RESIDUAL_FACTOR * np.sqrt(3.0) * sigma_s
    return good, prod, a
