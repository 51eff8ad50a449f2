"""From orthographic silhouettes to classifier inputs (paper, section 3.3, Figure 6).

Every view of a product is cropped to its silhouette and centred on a square black canvas
whose side is the product's largest view extent times `PAD` (one scale for all the views
of a product, so their proportions survive; the black border lets a random rotation cut
nothing), then resized to the network input (1:1, `INPUT` pixels). The same function
feeds training and inference.

PCA symmetry measures (the first stage's extra features): for the front, side and top
views, the mirror overlap (IoU) of the silhouette with itself about its vertical axis
through the centroid and about its principal axis, the tilt of the principal axis, the
eigenvalue ratio and the centroid's offset from the box centre; for the top and bottom
views the overlap with the circle of equal area (the rotational test).

Profile curves (the second input branch): the front and right silhouettes' widths row by
row, base to top, resampled to `PROFILE_SAMPLES` heights by area (sub-pixel, the same at any
view resolution), smoothed by a 1-D median filter (paper, section 3.4), divided by the
product's largest view extent; with their slopes over a few samples (the derivative analysis
of section 3.4: slope changes are where the profiles stand) and the offset of each row's
centre from the view's centre (asymmetry). A small 1-D CNN reads them beside the image CNN.
"""
from __future__ import annotations

import cv2
import numpy as np

CANVAS = 128
INPUT = 96
PAD = 1.3
VIEW_NAMES = ("front", "rear", "left", "right", "top", "bottom")
#: the views the cascade reads (its canvases, the classify stage's silhouettes)
CASCADE_VIEWS = ("front", "right", "top", "bottom")
N_FEATURES = 17
PROFILE_SAMPLES = 128
PROFILE_VIEWS = ("front", "right")
PROFILE_CHANNELS = 8  # width, slope, slope change and centre offset, of the front and of the right view
PROFILE_MEDIAN = 3    # samples of the median filter
SLOPE_STEP = 3        # samples each side of the slope estimate
SLOPE_GAIN = 20.0     # slopes (width per unit of relative height) enter as asinh(SLOPE_GAIN x slope)
PROFILE_SMOOTH = 2.0  # samples (Gaussian sigma) the network's widths are smoothed by before their slopes


def _bbox(sil: np.ndarray) -> tuple[int, int, int, int]:
    rows = np.flatnonzero(sil.any(axis=1))
    cols = np.flatnonzero(sil.any(axis=0))
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def canvases(sils: dict[str, np.ndarray], names: tuple[str, ...], size: int = CANVAS) -> dict[str, np.ndarray]:
    """(size, size) uint8 0/255 canvases of the named views, one common scale."""
    boxes = {n: _bbox(sils[n]) for n in names}
    side = max(max(b[1] - b[0], b[3] - b[2]) for b in boxes.values()) * PAD
    scale = size / side
    out = {}
    for n in names:
        y0, y1, x0, x1 = boxes[n]
        crop = sils[n][y0:y1, x0:x1].astype(np.uint8) * np.uint8(255)
        h, w = crop.shape
        nh, nw = max(1, int(round(h * scale))), max(1, int(round(w * scale)))
        small = cv2.resize(crop, (nw, nh), interpolation=cv2.INTER_AREA)
        can = np.zeros((size, size), np.uint8)
        oy, ox = (size - nh) // 2, (size - nw) // 2
        can[oy:oy + nh, ox:ox + nw] = np.where(small >= 128, 255, 0).astype(np.uint8)
        out[n] = can
    return out


def to_input(canvas: np.ndarray, size: int = INPUT) -> np.ndarray:
    """(size, size) float32 in [0, 1] from a uint8 canvas."""
    return cv2.resize(canvas.astype(np.float32) / 255.0, (size, size), interpolation=cv2.INTER_AREA)


def _pca(sil: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ys, xs = np.nonzero(sil)
    P = np.stack([xs, ys], 1).astype(np.float64)
    c = P.mean(axis=0)
    ev, evec = np.linalg.eigh(np.cov((P - c).T) + 1e-9 * np.eye(2))
    return c, ev, evec


def _mirror_iou(sil: np.ndarray, c: np.ndarray, axis: np.ndarray) -> float:
    """IoU of the silhouette with its reflection about the line through c along `axis`."""
    a = axis / np.linalg.norm(axis)
    R = 2 * np.outer(a, a) - np.eye(2)  # reflection about the line
    t = c - R @ c
    M = np.hstack([R, t[:, None]]).astype(np.float32)
    s = sil.astype(np.uint8)
    m = cv2.warpAffine(s, M, (s.shape[1], s.shape[0]), flags=cv2.INTER_NEAREST, borderValue=0)
    inter = np.count_nonzero(s & m)
    union = np.count_nonzero(s | m)
    return inter / max(union, 1)


def circle_iou(sil: np.ndarray) -> float:
    """IoU of a silhouette with the circle of the same area at its centroid."""
    ys, xs = np.nonzero(sil)
    if xs.size == 0:
        return 0.0
    cx, cy = xs.mean(), ys.mean()
    r = np.sqrt(xs.size / np.pi)
    yy, xx = np.mgrid[0:sil.shape[0], 0:sil.shape[1]]
    disk = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
    s = sil > 0
    return float(np.count_nonzero(s & disk) / max(np.count_nonzero(s | disk), 1))


def symmetry_features(cans: dict[str, np.ndarray]) -> np.ndarray:
    """(N_FEATURES,) float32 PCA symmetry measures of the front, right, top and bottom canvases."""
    f: list[float] = []
    for n in ("front", "right", "top"):
        s = cans[n] > 0
        c, ev, evec = _pca(s)
        major = evec[:, 1]
        vertical = np.array([0.0, 1.0]) if n != "top" else np.array([1.0, 0.0])
        tilt = abs(float(major[0] * vertical[1] - major[1] * vertical[0]))  # |sin| to the reference axis
        f.append(_mirror_iou(s, c, np.array([0.0, 1.0])))  # about the vertical through the centroid
        f.append(_mirror_iou(s, c, major))
        ratio = float(np.sqrt(ev[0] / ev[1]))
        # the principal axis is only defined for an elongated silhouette: weight by elongation
        f.append((min(tilt, 1 - tilt) if n == "top" else tilt) * (1 - ratio))
        f.append(ratio)
        y0, y1, x0, x1 = _bbox(s)
        f.append(abs(c[0] - (x0 + x1 - 1) / 2) / max(x1 - x0, 1))
    f.append(circle_iou(cans["top"] > 0))
    f.append(_mirror_iou(cans["top"] > 0, _pca(cans["top"] > 0)[0], np.array([1.0, 0.0])))
    return np.asarray(f, np.float32)


def _resample(v: np.ndarray, n: int) -> np.ndarray:
    """(n,) float32: `v` resampled by area (downsampling) or linearly (upsampling)."""
    v = np.asarray(v, np.float32).reshape(-1, 1)
    interp = cv2.INTER_AREA if len(v) >= n else cv2.INTER_LINEAR
    return cv2.resize(v, (1, n), interpolation=interp).ravel()


def profile_curves(sils: dict[str, np.ndarray], n: int = PROFILE_SAMPLES) -> np.ndarray:
    """(PROFILE_CHANNELS, n) float32 profile curves of the front and right silhouettes (bool, or
    the covered share of each pixel), base to top (see the module docstring)."""
    from scipy.ndimage import median_filter

    boxes = {v: _bbox(sils[v]) for v in PROFILE_VIEWS}
    scale = float(max(max(b[1] - b[0], b[3] - b[2]) for b in boxes.values()))
    widths, centres = [], []
    for v in PROFILE_VIEWS:
        y0, y1, x0, x1 = boxes[v]
        crop = np.asarray(sils[v][y0:y1, x0:x1][::-1], np.float32)  # base first
        cnt = crop.sum(axis=1)
        cols = np.arange(crop.shape[1], dtype=np.float32) - (crop.shape[1] - 1) / 2
        mom = crop @ cols
        w = _resample(cnt, n)
        c = _resample(mom, n) / np.maximum(w, 1e-3)
        w = median_filter(w, PROFILE_MEDIAN, mode="nearest") / scale
        c = median_filter(np.where(w > 0, c, 0.0), PROFILE_MEDIAN, mode="nearest") / scale
        widths.append(w)
        centres.append(c)
    ds = [slope_channels(w) for w in widths]
    return np.stack(widths + [d[0] for d in ds] + [d[1] for d in ds] + centres).astype(np.float32)


ROTATIONAL_SPREAD = 0.15  # `front_side_spread` up to which the front and side views are one outline
SPREAD_QUANTILE = 75       # percent of the heights `front_side_spread` reads


def front_side_spread(prof: np.ndarray) -> float:
    """How far the front and side silhouettes of one product are from one outline: the
    SPREAD_QUANTILE-th percentile over heights of |front width - side width|, in units of the
    larger width. A solid of revolution gives 0 (up to 0.07 from views scaled by 3% each,
    rounded to a coarse grid, with noisy edges); a tube whose flat crimp faces the front view
    0.35-0.8, its side view narrowing to the crimp's thickness."""
    p = np.asarray(prof, np.float32)
    wf, wr = p[0], p[1]
    top = float(max(wf.max(), wr.max()))
    if top <= 0:
        return 0.0
    return float(np.percentile(np.abs(wf - wr), SPREAD_QUANTILE)) / top


def condition_profiles(prof: np.ndarray) -> np.ndarray:
    """The network's view of `profile_curves` (or a batch of them): widths smoothed by a Gaussian of
    PROFILE_SMOOTH samples (the steps of a pixel grid or of a voxel reconstruction are not slope
    changes), slopes and slope changes recomputed from the smoothed widths."""
    from scipy.ndimage import gaussian_filter1d

    p = np.array(prof, np.float32, copy=True)
    flat = p.reshape(-1, *p.shape[-2:])
    nv = len(PROFILE_VIEWS)
    for q in flat:
        for v in range(nv):
            q[v] = gaussian_filter1d(q[v], PROFILE_SMOOTH, mode="nearest")
            q[nv + v], q[2 * nv + v] = slope_channels(q[v])
    return flat.reshape(p.shape)


def _diff(w: np.ndarray) -> np.ndarray:
    """Derivative of a curve sampled at len(w) heights over +-SLOPE_STEP samples, per unit of relative height."""
    k = SLOPE_STEP
    pad = np.pad(np.asarray(w, np.float32), k, mode="edge")
    return ((pad[2 * k:] - pad[:-2 * k]) / (2 * k) * len(w)).astype(np.float32)


def slope_channels(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(slope, change of slope) of a width curve, each compressed as asinh(SLOPE_GAIN x value): a
    taper of a few mm and a shoulder of 60 degrees both stay in a range a network reads well."""
    d1 = _diff(w)
    d2 = _diff(d1) / len(w) * 8  # change of slope over about 8 samples
    return (np.arcsinh(SLOPE_GAIN * d1).astype(np.float32), np.arcsinh(SLOPE_GAIN * d2).astype(np.float32))


def product_inputs(sils: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Canvases of every view the cascade uses and the symmetry features."""
    cans = canvases(sils, CASCADE_VIEWS)
    return cans, symmetry_features(cans)
