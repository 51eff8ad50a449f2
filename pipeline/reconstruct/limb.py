"""A rounded product's dark limb: the clean-plate mask and its boundary coverage corrected
where the product's radiance falls towards its outline (`limb_growth`, `limb_shares`)."""
from __future__ import annotations

import functools

import cv2
import numpy as np

from pipeline.reconstruct.masks import BoundaryCoverage
from pipeline.reconstruct.matting import COVERAGE_SNAP

LIMB_INNER_PX = 3  # `limb_shares`: pixels sampled inside the boundary pixel along the normal
LIMB_STEPS = np.linspace(0.0, 1.0, 41)  # and the outline positions tried within the boundary pixel


@functools.lru_cache(maxsize=1)
def _limb_design() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`limb_shares`' model at every outline position of `LIMB_STEPS`: the coefficients of
    ``a`` and ``b`` in each pixel's value ((steps, K + 1) each) and the inverse normal matrices
    ((steps, 2, 2))."""
    s = LIMB_STEPS[:, None]
    k = np.arange(1, LIMB_INNER_PX + 1, dtype=float)[None, :]
    A = np.hstack([s, np.ones((len(LIMB_STEPS), LIMB_INNER_PX))])
    Q = np.hstack([s ** 1.5, (s + k) ** 1.5 - (s + k - 1) ** 1.5]) * (2.0 / 3.0)
    M = np.stack([np.stack([(A * A).sum(1), (A * Q).sum(1)], 1), np.stack([(A * Q).sum(1), (Q * Q).sum(1)], 1)], 1)
    return A, Q, np.linalg.inv(M)


def limb_shares(image: np.ndarray, mask: np.ndarray, background: np.ndarray, rows: np.ndarray,
                cols: np.ndarray, noise: float) -> tuple[np.ndarray, np.ndarray]:
    """The product's share of the pixels ``(rows, cols)`` beside ``mask``'s boundary, from the
    colour profile along the boundary's normal: (shares in [0, 1], decidable).

    Near its outline a rounded product is darker than further in: at a distance u from the
    outline the surface normal is at an angle of about sqrt(2 u / R) from the plane of the
    outline, so a lit face's radiance rises like ``a + b sqrt(u)`` (a: the light that reaches
    the limb at grazing angles). Against the colour one pixel in, the blend of `_matte` reads
    such an outline pixel as mostly background (on the simulated rig's white bottle 040201,
    9,497 pixels of product lay outside the masks of its 75 views). Here the pixel and
    ``LIMB_INNER_PX`` pixels inward along the normal (of the mask smoothed by 1.5 px) are
    projected on the colour direction from the background B to the innermost one; pixel k
    covers ``u`` in ``[s + k - 1, s + k]`` when the outline lies ``s`` pixels into the first
    one, so its value is the integral of ``a + b sqrt(u)`` over that span (``a s + 2/3 b
    s^1.5`` for the first). For each ``s`` of `LIMB_STEPS` ``a`` and ``b`` follow by least
    squares; the ``s`` that fits best is the share. A flat face (b = 0) gives the blend of
    `_matte` back. Decidable where the innermost colour differs from B by more than 3 noise
    levels."""
    I = image.astype(np.float32)
    g = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 1.5)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)[rows, cols]
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)[rows, cols]
    norm = np.hypot(gx, gy)
    nx, ny = gx / np.maximum(norm, 1e-9), gy / np.maximum(norm, 1e-9)  # inward
    x, y = cols.astype(np.float32), rows.astype(np.float32)
    B = background[rows, cols].astype(np.float32)
    samples = [I[rows, cols]]
    for k in range(1, LIMB_INNER_PX + 1):
        mx = (x + k * nx).astype(np.float32)[:, None]
        my = (y + k * ny).astype(np.float32)[:, None]
        samples.append(cv2.remap(I, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[:, 0, :])
    u = samples[-1] - B
    contrast = np.linalg.norm(u, axis=1)
    u /= np.maximum(contrast, 1e-6)[:, None]
    v = np.stack([np.einsum("ij,ij->i", c - B, u) for c in samples], axis=1)  # (n, K + 1)
    # Least squares for every outline position at once: for position s the residual is
    # |v|^2 - [v.A_s, v.Q_s] M_s^-1 [v.A_s, v.Q_s]^T, M_s the 2x2 normal matrix of (A_s, Q_s).
    A, Q, Minv = _limb_design()
    ra, rq = v @ A.T, v @ Q.T  # (n, steps)
    fit = Minv[:, 0, 0] * ra * ra + 2.0 * Minv[:, 0, 1] * ra * rq + Minv[:, 1, 1] * rq * rq
    share = LIMB_STEPS[np.argmax(fit, axis=1)].astype(np.float32)
    return share, (contrast > 3.0 * noise) & (norm > 1e-6)


def limb_growth(image: np.ndarray, mask: np.ndarray, background: np.ndarray, noise: float,
                coverage: BoundaryCoverage | None) -> tuple[np.ndarray, BoundaryCoverage | None]:
    """``mask`` and ``coverage`` corrected for a rounded product's dark limb (`limb_shares`):
    the pixels just outside the boundary that the limb covers more than half of join the mask,
    with the fitted share; the boundary pixels just inside it take the fitted share where it
    is larger than the blend's. Only ever more product: a pixel wrongly added costs a
    silhouette little (the other views carve it away), a pixel of product left out cuts the
    hull in that view."""
    m8 = mask.astype(np.uint8)
    k3 = np.ones((3, 3), np.uint8)
    if not cv2.erode(m8, k3, iterations=LIMB_INNER_PX).any():
        return mask, coverage
    ring = (cv2.dilate(m8, k3) > 0) & (cv2.erode(m8, k3) == 0)
    ry, rx = np.nonzero(ring)
    share, ok = limb_shares(image, mask, background, ry, rx, noise)
    outside = ~mask[ry, rx]
    add = ok & outside & (share > 0.5)
    out = mask.copy()
    out[ry[add], rx[add]] = True
    if coverage is None:
        return out, None
    fitted = np.full(mask.shape, -1.0, np.float32)  # the fitted shares, on their pixel's side of the new mask
    fitted[ry[ok], rx[ok]] = np.where(out[ry[ok], rx[ok]], np.maximum(share[ok], 0.5), np.minimum(share[ok], 0.5))
    fitted[fitted > 1.0 - COVERAGE_SNAP] = 1.0
    f = fitted[coverage.rows, coverage.cols]
    was_out = ~mask[coverage.rows, coverage.cols]
    # outside pixels that joined take the fitted share; inside ones a larger fitted share
    take = (was_out & out[coverage.rows, coverage.cols]) | (~was_out & (f > coverage.share))
    shares = np.where(take, f, coverage.share).astype(np.float32)
    listed = np.zeros(mask.shape, bool)
    listed[coverage.rows, coverage.cols] = True
    new = add & ~listed[ry, rx]  # joined pixels the blend had left out (undecidable there)
    return out, BoundaryCoverage(np.concatenate([coverage.rows, ry[new].astype(np.int32)]),
                                 np.concatenate([coverage.cols, rx[new].astype(np.int32)]),
                                 np.concatenate([shares, fitted[ry[new], rx[new]]]))
