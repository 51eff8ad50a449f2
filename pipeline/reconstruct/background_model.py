"""Background model: the product masks of a capture without the empty rig's images.

The plate is a plane (z = 0) seen by every camera: a pixel of view A that shows the plate at
point p must show the same colour as p in the other views taken at the same turntable
position (the lights are fixed, so a shadow cast on p is the same in all of them), unless the
product hides p from A. The median over other views of p's colour, warped into A through the
plane homographies, is therefore a picture of A's plate with its targets and shadows but
without the product. Off the plate, the backdrop is modelled by its robust colour statistics
at the image border.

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

from typing import TYPE_CHECKING

import cv2
import numpy as np

from pipeline.reconstruct.capture import Capture, View
from pipeline.reconstruct.hull import SilhouetteField, carve_field, mesh_field
from pipeline.reconstruct.masks import _clean, fill_holes

if TYPE_CHECKING:
    from pipeline.reconstruct.segment import SegmentConfig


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
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(h, w) float32 colour difference of ``image`` to its background model, at work scale;
    with the model of the plate (the references' median, RGB float32) and the whole background
    (the plate's inside from it, the backdrop's typical colour elsewhere).

    refs : (view at work scale, work-scale image, mask of the product in it or None) of the
        references (`_pick_references`).
    fallback : this view's plate model of the first pass: its typical plate colour is taken
        where no reference sees the plate.
    """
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
        med = _plate_median(HA, small, refs, on_plate, fallback)
        dd = _range_distance(med, lab, cfg.lightness_weight)
        diff[on_plate] = np.minimum(diff[on_plate], dd[on_plate])
    off = ~inner
    if off.any():
        d_off, ref = _backdrop_difference(lab, off, cfg.lightness_weight)
        diff[off] = np.minimum(diff[off], d_off)
    diff[~np.isfinite(diff)] = 0.0
    bg_rgb = np.empty(small.shape, np.float32)
    bg_rgb[:] = cv2.cvtColor(ref.reshape(1, 1, 3).astype(np.float32), cv2.COLOR_Lab2RGB).reshape(3) * 255.0 if off.any() else 0
    plate_bg = med if refs and on_plate.any() else small.astype(np.float32)
    bg_rgb[inner] = plate_bg[inner]
    return diff, plate_bg, bg_rgb


def _warped_reference(HA: np.ndarray, ref: tuple[View, np.ndarray, np.ndarray | None], small: np.ndarray,
                      on_plate: np.ndarray) -> np.ndarray:
    """One reference warped into the view through the plate (work scale, float32 RGB, NaN
    where it does not see the plate), its exposure matched to the view's on the plate."""
    rv, rimg, rmask = ref
    h, w = small.shape[:2]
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
    return wimg


def _plate_median(HA: np.ndarray, small: np.ndarray, refs: list[tuple[View, np.ndarray, np.ndarray | None]],
                  on_plate: np.ndarray, fallback: np.ndarray | None) -> np.ndarray:
    """The view's plate without the product: per pixel the median of the references that see
    it (`_warped_reference`); where none does, the view's own colour, or with ``fallback``
    its typical plate colour."""
    warped = [_warped_reference(HA, ref, small, on_plate) for ref in refs]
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
    return med


def _range_distance(med: np.ndarray, lab: np.ndarray, wl: float) -> np.ndarray:
    """(h, w) colour difference of ``lab`` to the plate model ``med`` (RGB), tolerating a pixel
    or two of misregistration (target edges, foreshortened warps): the distance to the range of
    the model over a 5x5 neighbourhood, per channel, lightness weighted by ``wl``."""
    bg = _lab(np.clip(med, 0, 255))
    k = np.ones((5, 5), np.uint8)
    lo = cv2.erode(bg, k)
    hi = cv2.dilate(bg, k)
    d = np.maximum(lo - lab, 0) + np.maximum(lab - hi, 0)
    return np.sqrt((wl * d[..., 0]) ** 2 + d[..., 1] ** 2 + d[..., 2] ** 2)


def _backdrop_difference(lab: np.ndarray, off: np.ndarray, wl: float) -> tuple[np.ndarray, np.ndarray]:
    """The off-plate pixels' colour difference to the backdrop (beyond the spread of its
    robust colour statistics near the image border), and the backdrop's Lab colour."""
    h, w = off.shape
    border = np.zeros((h, w), bool)
    b = max(2, int(0.04 * min(h, w)))
    border[:b] = border[-b:] = True
    border[:, :b] = border[:, -b:] = True
    sample = lab[border & off]
    if sample.size == 0:
        sample = lab[off]
    ref = np.median(sample, axis=0)
    d = _distance(lab, ref[None, None, :], wl)
    spread = float(np.percentile(_distance(sample, ref[None, :], wl), 90))
    return np.maximum(d[off] - spread, 0.0), ref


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


def segment_modelled_background(capture: Capture, cfg: SegmentConfig, images: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Bool product mask of every view of ``capture`` against its modelled background (no
    empty-rig images; every mask empty where no view shows a product).

    Two passes: the second ignores, in every reference, what the first found to be product,
    so that products seen by several references do not leak into the plate background. With
    ``cfg.hull_consistency`` the masks are the ones the views agree on (`_consistent_masks`).
    """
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
    # importing it runs pipeline.views's package, whose stage reads captures through this one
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
