"""Separating the product from the backdrop and the plate in every view.

Clean plate (default when the capture has ``background/``). Every image is differenced
against its own view of the empty rig, taken when the rig was calibrated (`clean_plate_mask`):
exposure matched per channel, colour difference against the sensor noise at half resolution,
plus a smoother difference for faces that differ from the plate by only a few levels, kept
by hysteresis; the boundary is then placed at full resolution where a pixel is half product,
half background (`edge_matting`). Cameras that moved since calibration get their empty-rig
image registered to the view first (plate targets' homography, `register_background`).
On the simulated default rig: median IoU 0.99-0.996 against the truth masks, masks unbiased
to about 0.1 px; about 20 ms per 1280x960 view. Known limit: a face with the plate's own
colour and shading is invisible where it stands over the plate; the hull then loses it in
those views.

Background model (captures without ``background/``). The plate is a plane (z = 0) seen by every camera: a pixel of view A that
shows the plate at point p must show the same colour as p in the other views taken at the
same turntable position (the lights are fixed, so a shadow cast on p is the same in all of
them), unless the product hides p from A. The median over other views of p's colour, warped
into A through the plane homographies, is therefore a picture of A's plate with its targets
and shadows but without the product. Off the plate, the backdrop is modelled by its robust
colour statistics at the image border.

Cues. The colour difference to that background (CIE Lab, distance to the background's
range over a 5x5 neighbourhood so that a pixel of misregistration at target edges does
not count) is thresholded; holes are filled (silhouettes are what carving needs) and only
components of a useful size are kept. Two passes: the second ignores, in each reference,
what the first found to be product (ghosts of the product warped onto the plate).

Consistency (default). Generous masks (half the threshold) carve a coarse hull that
tolerates one miss per point; stray pixels that the other views do not confirm (shadows,
target edges) are carved away and the hull's projection bounds each view's mask. The
boundary is then placed where a pixel is half product, half background
(`boundary_matting`), which is sub-pixel on high-contrast edges. Optional GrabCut
refinement in the product's box (off by default: slower and no better here).

Known weakness: product regions whose colour is within a few Lab units of the plate or
backdrop behind them (a grey product's shaded lower body on a grey plate) are lost; the
masks then have high precision (about 0.99 on the simulated rig) but a recall of 0.8-0.95,
and the hull loses those parts.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.errors import SegmentationError
from pipeline.reconstruct.capture import Capture, View
from pipeline.stage import StageConfig, option


@dataclass
class SegmentConfig(StageConfig):
    """Settings of the segmentation."""

    background: str = option("auto", "auto: difference every image against its view of the empty rig when the capture has background/ (clean plate), else model the background from the other views; clean_plate: require background/; model: always model it.", choices=("auto", "clean_plate", "model"))
    noise_factor: float = option(7.0, "Clean plate: a pixel is product candidate where its smoothed colour difference exceeds the background's typical difference by this many robust standard deviations.", min=2.0, max=50.0)
    strong_factor: float = option(3.0, "Clean plate: candidate regions must hold pixels this many times above the candidate threshold.", min=1.0, max=20.0)
    coverage: bool = option(True, "Clean plate: also measure the product's share of every boundary pixel (the matte), so that the carving places each silhouette's boundary within its pixels instead of on a pixel staircase.")
    limb_fit: bool = option(True, "Clean plate, with coverage: fit the colour profile along the boundary's normal with a rounded product's dark limb (radiance rising as the square root of the distance from its outline); pixels just outside the mask that it covers more than half of join it, and boundary pixels take its share where larger (`limb_growth`).")

    references: int = option(8, "Other views (same turntable position, other cameras) whose median forms each view's plate background.", min=1, max=24)
    threshold: float = option(4.5, "Colour difference (CIE Lab units, lightness weighted by `lightness_weight`) above which a pixel is product.", min=1.0, max=100.0)
    lightness_weight: float = option(1.0, "Weight of the lightness difference against the chroma difference (shadows and shading change lightness most).", min=0.0, max=2.0)
    grabcut_iterations: int = option(0, "GrabCut refinement iterations in the product's box (0: no refinement).", min=0, max=10)
    min_area_fraction: float = option(0.15, "Components smaller than this fraction of the largest are dropped.", min=0.0, max=1.0)
    hull_consistency: bool = option(True, "Keep only what the views agree on: a coarse hull carved from generous masks bounds every view's mask.")
    consistency_voxel_mm: float = option(2.0, "Voxel of the coarse consistency hull, mm.", min=0.5, max=10.0)
    work_scale: float = option(0.5, "Scale at which the background model and differences are computed (GrabCut runs at full size).", min=0.1, max=1.0)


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


def plate_homography(view: View) -> np.ndarray:
    """(3, 3) homography from plate coordinates (x, y, 1) in mm (z = 0) to view pixels."""
    return view.K @ np.column_stack([view.R[:, 0], view.R[:, 1], view.t])


def plate_mask(view: View, diameter: float, shrink_mm: float = 1.0) -> np.ndarray:
    """(h, w) bool: the plate disc in the view (distortion ignored)."""
    a = np.linspace(0, 2 * np.pi, 256, endpoint=False)
    r = diameter / 2 - shrink_mm
    pts = np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(a)], axis=1)
    uv, z = view.project(pts)
    m = np.zeros((view.height, view.width), np.uint8)
    if np.all(z > 0):
        cv2.fillPoly(m, [np.round(uv * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
    return m.astype(bool)


def _lab(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)


def _distance(a: np.ndarray, b: np.ndarray, wl: float) -> np.ndarray:
    d = a - b
    return np.sqrt((wl * d[..., 0]) ** 2 + d[..., 1] ** 2 + d[..., 2] ** 2)


def _pick_references(view: View, group: list[View], n: int) -> list[View]:
    """Other cameras' views of the same turntable position, spread in azimuth around ``view``."""
    others = [v for v in group if v.camera != view.camera]
    c0 = view.centre

    def az(v: View) -> float:
        c = v.centre
        return float(np.arctan2(c[1], c[0]) - np.arctan2(c0[1], c0[0])) % (2 * np.pi)

    others.sort(key=az)
    if len(others) <= n:
        return others
    idx = np.round(np.linspace(0, len(others) - 1, n)).astype(int)
    return [others[i] for i in idx]


def background_difference(
    view: View, image: np.ndarray, refs: list[tuple[View, np.ndarray, np.ndarray | None]], diameter: float, cfg: SegmentConfig,
    fallback: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(h, w) float32 colour difference of ``image`` to its background model, at work scale."""
    s = cfg.work_scale
    w, h = int(round(view.width * s)), int(round(view.height * s))
    small = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA) if s != 1 else image
    lab = _lab(small)
    # The plate model covers the disc and a little beyond, the backdrop model everything but
    # the disc's inside; where both apply (the rim) a pixel is background if either explains it.
    sv = view.scaled(s)
    on_plate = plate_mask(sv, diameter, shrink_mm=-4.0)
    inner = plate_mask(sv, diameter, shrink_mm=4.0)
    diff = np.full((h, w), np.inf, np.float32)
    HA = plate_homography(view.scaled(s))
    if refs and on_plate.any():
        warped = []
        for rv, rimg, rmask in refs:
            HB = plate_homography(rv)
            M = HB @ np.linalg.inv(HA)  # A (work scale) pixel -> B pixel
            wimg = cv2.warpPerspective(rimg, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                       borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
            # Where the reference itself shows the product (first pass), it does not see the plate.
            ok = np.full(rimg.shape[:2], 255, np.uint8) if rmask is None else np.where(rmask, 0, 255).astype(np.uint8)
            valid = cv2.warpPerspective(ok, M, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP) > 0
            wimg = wimg.astype(np.float32)
            wimg[~valid] = np.nan
            # Per-view exposure: match the reference's plate brightness to A's.
            both = valid & on_plate
            if both.sum() > 100:
                ga = np.median(small[both].astype(np.float32), axis=0)
                gb = np.median(wimg[both], axis=0)
                wimg *= np.clip(ga / np.maximum(gb, 1.0), 0.5, 2.0)
            warped.append(wimg)
        stack = np.sort(np.stack(warped), axis=0)  # NaN (not seen) sorts last
        nvalid = np.sum(~np.isnan(stack[..., :1]), axis=0, keepdims=True)
        mid = np.maximum((nvalid - 1) // 2, 0)
        med = np.take_along_axis(stack, np.broadcast_to(mid, (1,) + stack.shape[1:]), axis=0)[0]
        med[np.broadcast_to(nvalid[0] == 0, med.shape)] = np.nan
        nan = np.isnan(med[..., 0])
        if fallback is None:
            med[nan] = small[nan]
        else:
            # Plate points no reference sees (all hide them behind the product): the plate's
            # typical colour in this view.
            med[nan] = np.median(fallback[on_plate], axis=0)
        bg = _lab(np.clip(med, 0, 255))
        # Tolerate a pixel or two of misregistration (target edges, foreshortened warps):
        # distance to the range of the background over a 5x5 neighbourhood, per channel.
        k = np.ones((5, 5), np.uint8)
        lo = cv2.erode(bg, k)
        hi = cv2.dilate(bg, k)
        d = np.maximum(lo - lab, 0) + np.maximum(lab - hi, 0)
        dd = np.sqrt((cfg.lightness_weight * d[..., 0]) ** 2 + d[..., 1] ** 2 + d[..., 2] ** 2)
        diff[on_plate] = np.minimum(diff[on_plate], dd[on_plate])
    off = ~inner
    if off.any():
        # Backdrop: robust colour statistics of the off-plate pixels near the image border.
        border = np.zeros((h, w), bool)
        b = max(2, int(0.04 * min(h, w)))
        border[:b] = border[-b:] = True
        border[:, :b] = border[:, -b:] = True
        sample = lab[border & off]
        if sample.size == 0:
            sample = lab[off]
        ref = np.median(sample, axis=0)
        d = _distance(lab, ref[None, None, :], cfg.lightness_weight)
        spread = float(np.percentile(_distance(sample, ref[None, :], cfg.lightness_weight), 90))
        diff[off] = np.minimum(diff[off], np.maximum(d[off] - spread, 0.0))
    diff[~np.isfinite(diff)] = 0.0
    bg_rgb = np.empty(small.shape, np.float32)
    bg_rgb[:] = cv2.cvtColor(ref.reshape(1, 1, 3).astype(np.float32), cv2.COLOR_Lab2RGB).reshape(3) * 255.0 if off.any() else 0
    plate_bg = med if refs and on_plate.any() else small.astype(np.float32)
    bg_rgb[inner] = plate_bg[inner]
    return diff, plate_bg, bg_rgb


def refine(image: np.ndarray, diff: np.ndarray, cfg: SegmentConfig, background: np.ndarray | None = None) -> np.ndarray:
    """Full-size bool mask from the work-scale difference map: threshold, clean, GrabCut, fill."""
    h, w = image.shape[:2]
    d = cv2.resize(diff, (w, h), interpolation=cv2.INTER_LINEAR)
    d = cv2.GaussianBlur(d, (0, 0), 1.0)
    t = cfg.threshold
    fg = d > t
    fg = cv2.morphologyEx(fg.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
    fg = cv2.morphologyEx(fg.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((7, 7), np.uint8)) > 0
    fg = _clean(fg, cfg.min_area_fraction)
    if not fg.any():
        return fg
    if cfg.grabcut_iterations > 0:
        ys, xs = np.nonzero(fg)
        pad = 12
        y0, y1 = max(0, ys.min() - pad), min(h, ys.max() + pad + 1)
        x0, x1 = max(0, xs.min() - pad), min(w, xs.max() + pad + 1)
        roi = image[y0:y1, x0:x1]
        dr = d[y0:y1, x0:x1]
        gm = np.full(dr.shape, cv2.GC_PR_BGD, np.uint8)
        gm[dr > 0.6 * t] = cv2.GC_PR_FGD
        core = cv2.erode((dr > 2.0 * t).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        gm[core] = cv2.GC_FGD
        gm[dr < 0.25 * t] = cv2.GC_BGD
        gm[:2, :] = gm[-2:, :] = cv2.GC_BGD
        gm[:, :2] = gm[:, -2:] = cv2.GC_BGD
        if (gm == cv2.GC_FGD).any() or (gm == cv2.GC_PR_FGD).any():
            bgd = np.zeros((1, 65), np.float64)
            fgd = np.zeros((1, 65), np.float64)
            try:
                cv2.grabCut(np.ascontiguousarray(roi[..., ::-1]), gm, None, bgd, fgd, cfg.grabcut_iterations, cv2.GC_INIT_WITH_MASK)
                sub = (gm == cv2.GC_FGD) | (gm == cv2.GC_PR_FGD)
                fg = np.zeros((h, w), bool)
                fg[y0:y1, x0:x1] = sub
                fg = _clean(fg, cfg.min_area_fraction)
            except cv2.error:
                pass  # keep the thresholded mask
    fg = fill_holes(fg)
    if background is not None and fg.any():
        fg = boundary_matting(image, fg, cv2.resize(background, (w, h), interpolation=cv2.INTER_LINEAR), t)
    return fg


def boundary_matting(image: np.ndarray, mask: np.ndarray, background: np.ndarray, min_contrast: float,
                     band_px: int = 8) -> np.ndarray:
    """Place the silhouette boundary where a pixel is half product, half background.

    Near the coarse boundary each pixel is modelled as a mix ``a F + (1 - a) B`` of the local
    product colour F (normalised convolution of the mask's core) and the background model B;
    ``a`` is the projection of ``I - B`` on ``F - B``. Thresholding ``a`` at 0.5 puts the edge
    where the image says it is, instead of where a blurred difference crosses a threshold.
    """
    I = image.astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    m8 = mask.astype(np.uint8)
    # The coarse mask may stand several pixels proud of a high-contrast edge: take the
    # product colour from well inside it and refine over a wide band.
    core = cv2.erode(m8, k, iterations=band_px).astype(np.float32)
    if not core.any():
        core = cv2.erode(m8, k, iterations=2).astype(np.float32)
    num = cv2.GaussianBlur(I * core[..., None], (0, 0), 6.0)
    den = cv2.GaussianBlur(core, (0, 0), 6.0)
    band = (cv2.dilate(m8, k, iterations=band_px) > 0) & (cv2.erode(m8, k, iterations=band_px) == 0)
    ok = band & (den > 0.005)
    F = num[ok] / den[ok][:, None]
    B = background[ok]
    FB = F - B
    n2 = np.sum(FB * FB, axis=1)
    good = n2 > (2.0 * min_contrast) ** 2
    a = np.sum((I[ok] - B) * FB, axis=1) / np.maximum(n2, 1e-6)
    out = mask.copy()
    idx = np.flatnonzero(ok.ravel())
    out.ravel()[idx[good]] = a[good] > 0.5
    out = _clean(out, 0.02)
    return fill_holes(out)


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


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """``mask`` (bool) with its holes filled: the background not 4-connected to the border
    (what `scipy.ndimage.binary_fill_holes` gives, by a flood fill, several times faster)."""
    h, w = mask.shape
    m = np.zeros((h + 2, w + 2), np.uint8)
    m[1:-1, 1:-1] = mask
    cv2.floodFill(m, None, (0, 0), 2, flags=4)
    return m[1:-1, 1:-1] != 2


def _clean(mask: np.ndarray, min_fraction: float) -> np.ndarray:
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask.astype(bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(areas >= max(20, min_fraction * areas.max())) + 1
    return np.isin(lab, keep)


LOW_CONTRAST_SIGMA = 2.0  # px at half resolution: the smoothing of the low-contrast difference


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
    # (odd kernels only: OpenCV anchors an even kernel off centre, which shifts the result)
    weak = cv2.morphologyEx(cand.astype(np.uint8), cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(weak, connectivity=8)
    if n <= 1:
        return np.zeros((h, w), bool), None
    strong = np.unique(lab[(d > cfg.strong_factor * t) & (lab > 0)])
    if strong.size == 0:
        return np.zeros((h, w), bool), None
    areas = stats[strong, cv2.CC_STAT_AREA]
    keep = strong[areas >= max(8, cfg.min_area_fraction * areas.max())]
    x0 = int(stats[keep, cv2.CC_STAT_LEFT].min())
    y0 = int(stats[keep, cv2.CC_STAT_TOP].min())
    x1 = int((stats[keep, cv2.CC_STAT_LEFT] + stats[keep, cv2.CC_STAT_WIDTH]).max())
    y1 = int((stats[keep, cv2.CC_STAT_TOP] + stats[keep, cv2.CC_STAT_HEIGHT]).max())
    # Full resolution in the product's box with a margin from here on.
    pad = 12
    y0, y1, x0, x1 = max(0, y0 - pad), min(h // 2, y1 + pad), max(0, x0 - pad), min(w // 2, x1 + pad)
    sub = np.isin(lab[y0:y1, x0:x1], keep).astype(np.uint8)
    sub = cv2.morphologyEx(sub, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    Y0, Y1, X0, X1 = 2 * y0, min(h, 2 * y1), 2 * x0, min(w, 2 * x1)
    full = cv2.resize(sub, (X1 - X0, Y1 - Y0), interpolation=cv2.INTER_NEAREST) > 0
    full = fill_holes(full)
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


def register_background(image: np.ndarray, background: np.ndarray, dictionary: str | None) -> np.ndarray | None:
    """``background`` warped onto ``image`` by the homography of the plate targets both show,
    for a camera that moved since the rig was calibrated (a camera turned on its mount moves
    the whole view by a homography). None when fewer than two targets are found in both."""
    from pipeline.reconstruct.calibration import detect_targets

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


def segment_clean_plate(capture: Capture, cfg: SegmentConfig, images: dict[str, np.ndarray],
                        realign: frozenset[str] | set[str] = frozenset(),
                        coverage: dict[str, BoundaryCoverage] | None = None) -> dict[str, np.ndarray]:
    """Masks of every view of a capture that has its empty-rig images (``background/``).

    realign : cameras whose empty-rig images no longer line up with their views (moved since
        calibration): their backgrounds are registered to each image first
        (`register_background`).
    coverage : when given (and ``cfg.coverage``), filled with each view's `BoundaryCoverage`
        (views with an exactly aligned background and a product only).
    """
    from concurrent.futures import ThreadPoolExecutor

    want = coverage is not None and cfg.coverage

    def one(v: View) -> tuple[np.ndarray, BoundaryCoverage | None]:
        bg = v.read_background()
        if v.camera in realign:
            bg = register_background(images[v.name], bg, capture.aruco_dictionary)
            if bg is None:  # cannot line it up: a mask from it would be the misregistration
                return np.zeros((v.height, v.width), bool), None
            return clean_plate_matte(images[v.name], bg, cfg, tolerance_px=1, coverage=False)
        return clean_plate_matte(images[v.name], bg, cfg, coverage=want)

    # OpenCV releases the interpreter lock: the views run side by side.
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = dict(zip((v.name for v in capture.views), pool.map(one, capture.views)))
    if want:
        coverage.update({name: cov for name, (_, cov) in results.items() if cov is not None})
    return {name: m for name, (m, _) in results.items()}


def uses_clean_plate(capture: Capture, cfg: SegmentConfig) -> bool:
    """Whether `segment_capture` differences against the empty rig's images for ``capture``."""
    return cfg.background != "model" and all(v.background_path is not None for v in capture.views)


def segment_capture(capture: Capture, cfg: SegmentConfig, images: dict[str, np.ndarray] | None = None,
                    realign: frozenset[str] | set[str] = frozenset(),
                    coverage: dict[str, BoundaryCoverage] | None = None) -> dict[str, np.ndarray]:
    """Bool product mask for every view of ``capture`` (view name -> (h, w) bool).

    realign : cameras that moved since calibration (their empty-rig images are registered
        to the views first; clean-plate segmentation only).
    coverage : filled with the views' boundary coverage where the clean-plate segmentation
        measures it (`segment_clean_plate`); left empty for modelled backgrounds.

    Raises `SegmentationError` when no view shows a product.
    """
    images = images if images is not None else {v.name: v.read_image() for v in capture.views}
    if cfg.background == "clean_plate" and not uses_clean_plate(capture, cfg):
        missing = [v.name for v in capture.views if v.background_path is None]
        raise SegmentationError(
            f"segmentation 'clean_plate' needs the empty rig's image of every view in {capture.root / 'background'}; "
            f"missing for {len(missing)} view(s): {', '.join(missing[:6])}{' ...' if len(missing) > 6 else ''}")
    if uses_clean_plate(capture, cfg):
        masks = segment_clean_plate(capture, cfg, images, realign, coverage)
        if not any(m.any() for m in masks.values()):
            raise SegmentationError(
                f"no product found in any of the {len(masks)} views of {capture.root}: every image matches "
                "its view of the empty rig (is the plate empty?)")
        return masks
    groups: dict[float, list[View]] = {}
    for v in capture.views:
        groups.setdefault(round(v.turntable_deg, 6), []).append(v)
    s = cfg.work_scale
    small = {
        n: (cv2.resize(img, (int(round(img.shape[1] * s)), int(round(img.shape[0] * s))), interpolation=cv2.INTER_AREA) if s != 1 else img)
        for n, img in images.items()
    }
    masks: dict[str, np.ndarray] = {}
    first: dict[str, np.ndarray] | None = None
    medians: dict[str, np.ndarray] = {}
    diffs: dict[str, np.ndarray] = {}
    bgs: dict[str, np.ndarray] = {}
    # Two passes: the second ignores, in every reference, what the first found to be product,
    # so that products seen by several references do not leak into the plate background.
    for final in (False, True):
        masks = {}
        for v in capture.views:
            group = groups[round(v.turntable_deg, 6)]
            refs = _pick_references(v, group, cfg.references)
            # References are warped from work-scale images: fold the scale into their homography.
            ref_pairs = [(rv.scaled(s), small[rv.name], None if first is None else first[rv.name]) for rv in refs]
            diff, med, bg_rgb = background_difference(v, images[v.name], ref_pairs, capture.plate_diameter, cfg,
                                              fallback=medians.get(v.name))
            if final:
                if cfg.hull_consistency:
                    diffs[v.name], bgs[v.name] = diff, bg_rgb
                else:
                    masks[v.name] = refine(images[v.name], diff, cfg, bg_rgb)
            else:
                medians[v.name] = med
                masks[v.name] = cv2.GaussianBlur(diff, (0, 0), 1.0) > 0.6 * cfg.threshold
        first = masks
    if cfg.hull_consistency:
        masks = _consistent_masks(capture, images, diffs, bgs, cfg)
    if not any(m.any() for m in masks.values()):
        raise SegmentationError(
            f"no product found in any of the {len(masks)} views of {capture.root}: every image matches "
            "the backdrop and plate (is the plate empty?)"
        )
    return masks


def _consistent_masks(capture: Capture, images: dict[str, np.ndarray], diffs: dict[str, np.ndarray],
                      bgs: dict[str, np.ndarray], cfg: SegmentConfig) -> dict[str, np.ndarray]:
    """Masks that the views agree on.

    Generous masks (half the threshold: few product pixels lost, many stray background
    pixels) carve a coarse hull that tolerates a miss per point; stray pixels that other views
    do not confirm are carved away, so the hull's projection bounds each view's product. The
    final mask is the generous mask inside that projection, holes filled, its boundary placed
    by `boundary_matting`.
    """
    from pipeline.reconstruct.hull import SilhouetteField, carve_field, mesh_field
    from pipeline.views.raster import coverage

    s = cfg.work_scale
    gen: dict[str, np.ndarray] = {}
    k7 = np.ones((7, 7), np.uint8)
    for name, d in diffs.items():
        g = cv2.GaussianBlur(d, (0, 0), 1.0) > 0.5 * cfg.threshold
        g = cv2.morphologyEx(g.astype(np.uint8), cv2.MORPH_CLOSE, k7) > 0
        gen[name] = fill_holes(g)
    views = [v for v in capture.views if gen[v.name].any()]
    empty = {v.name: np.zeros((v.height, v.width), bool) for v in capture.views}
    if len(views) < 3:
        return empty
    small_views = [v.scaled(s) for v in views]
    field = SilhouetteField.from_masks(small_views, [gen[v.name] for v in views], misses=1 if len(views) > 6 else 0)
    r = capture.plate_diameter / 2
    try:
        grid = carve_field(field, (np.array([-r, -r, 0.0]), np.array([r, r, 450.0])), cfg.consistency_voxel_mm, 8.0)
        hull = mesh_field(grid, keep_largest=True)
    except Exception:  # nothing consistent: no product
        return empty
    out = dict(empty)
    for v in capture.views:
        uv, z = v.project(hull.vertices)
        if not np.all(z > 0):
            continue
        proj = coverage(uv, hull.faces, (v.height, v.width))
        # The coarse hull rounds edges and corners by up to about a voxel: widen its outline.
        r_px = int(np.ceil(1.5 * cfg.consistency_voxel_mm * v.focal / float(np.median(z)))) + 1
        proj = cv2.dilate(proj.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r_px + 1, 2 * r_px + 1))) > 0
        g = cv2.resize(gen[v.name].astype(np.uint8), (v.width, v.height), interpolation=cv2.INTER_LINEAR) > 0
        m = fill_holes(g & proj)
        m = _clean(m, cfg.min_area_fraction)
        if m.any():
            bg = cv2.resize(bgs[v.name], (v.width, v.height), interpolation=cv2.INTER_LINEAR)
            m = boundary_matting(images[v.name], m, bg, cfg.threshold) & proj
        out[v.name] = m
    return out
