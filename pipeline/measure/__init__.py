"""The measurement stage: an archetype's parameters from the orthographic silhouettes
(paper, section 3.4).

    from pipeline.measure import MeasureConfig, measure_views
    result = measure_views(Path("job"), "050302")   # reads job/views/, writes job/measure/

Steps: silhouette curves of the front, right (side) and top views (`cv2.findContours`,
sub-pixel edges, 1D median filter; `pipeline.measure.silhouette`); derivative analysis of the
half-front and half-side profiles placing the archetype's reference geometries in Z, sizes
read at those heights (`pipeline.measure.families`); refinement by least squares over the
archetype's parameters against the model's own silhouettes, residual reported
(`pipeline.measure.fit`); section-shape parameters fitted to the top outline (corner radius)
or, for a bottle's squareness, to the half-profile of the diagonal ``front_right`` view, which
sees every section's shape (the top outline shows only the widest sections; without the
diagonal view the top outline is used). Rotational products (families 04 and 05 with circular top views) also get their
(radius, z) profile points straight from the silhouettes, for `catalog.revolve`; where the top
shows a rolled rim (a band standing out from the wall and falling again at the crest, as a
can's seam), the lid is modeled recessed inside it, as deep as the rim band is tall: the
silhouettes cannot see into a rim (`top_rim`, `recessed_lid`; ``recessed_lid=False`` turns it
off). The stations of a smooth (PCHIP) body that the derivative analysis cannot place are
searched on the profiles themselves (`pipeline.measure.families.smooth_station_search`).

Outputs under ``job/measure/``:
  ``measurements.json``  archetype, rotational, parameters (name -> value), and per parameter
                         its view, the curve feature it came from, the first (derivative
                         analysis) and refined values, its uncertainty, its range and whether it
                         is in range and meets the catalog's constraints; the refinement's
                         residual; ``needs_review`` and its reasons; the revolve ``profile``
                         and, where the top has one, its ``rim`` (wall, crest and lid radii,
                         lid depth, mm);
  ``stage.json``.

A value out of its range is reported (``needs_review``), never clamped here. Empty views and a
product cut off by the view border raise `EmptyViewError` / `CutOffError`.
"""
from __future__ import annotations

import itertools
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.measure.errors import CutOffError, EmptyViewError, MeasureError, UnmeasurableError
from pipeline.measure.families import Initial, measure_initial
from pipeline.measure.fit import _rows, profile_residual, refine, refine_diagonal, refine_top
from pipeline.measure.silhouette import Profile, View, load_views, product_blob, top_radial, vertical_profile
from pipeline.measure.review import REVIEW_PATH, ReviewModel, load_review
from pipeline.measure.review import features as review_features
from pipeline.stage import StageConfig, open_stage, option, write_json

__all__ = ["MeasureConfig", "measure_views", "measure", "measure_candidate", "measure_candidates", "choose_candidate",
           "candidate_order", "measure_candidates_pruned", "MeasureError", "EmptyViewError", "CutOffError",
           "UnmeasurableError", "revolve_profile", "top_rim", "recessed_lid"]

STAGE = "measure"
TOP_ANGLES = np.linspace(0, 2 * np.pi, 180, endpoint=False)
#: XY direction across which the diagonal ``front_right`` view measures half-sizes.
DIAGONAL = np.array([np.sqrt(0.5), np.sqrt(0.5)])


@dataclass
class MeasureConfig(StageConfig):
    """Settings of the measurement stage."""

    median_px: int = option(5, "Length of the 1D median filter along Z on the half-profiles, pixels.", min=1, max=31)
    max_nfev: int = option(80, "Most model evaluations of the least-squares refinement.", min=0, max=2000)
    max_rms_mm: float = option(0.6, "Refinement residual (RMS, mm) above which the fit needs review.", min=0.0)
    max_uncertainty_mm: float = option(2.0, "Parameter uncertainty (mm) above which it needs review.", min=0.0)
    profile_tolerance_mm: float = option(0.05, "Largest distance of the revolve profile's polyline from the measured points, mm.", min=0.001, max=5.0)
    profile_max_points: int = option(40, "Most points of the revolve profile.", min=4, max=400)
    recessed_lid: bool = option(True, "Model a rotational product's lid recessed inside a rim that its top shows (as deep as the rim band is tall).")
    rim_min_mm: float = option(0.4, "Least radius by which a rim stands out from the wall below it, mm.", min=0.05, max=10.0)
    rim_max_mm: float = option(10.0, "Tallest rim band at the top, mm.", min=1.0, max=50.0)
    round_circle_tolerance: float = option(0.012, "Top outline radius spread (std / mean) under which a product is rotational.", min=0.0, max=0.5)
    choice: str = option("calibrated", "How the candidate archetypes are weighed (`candidate_order`): 'calibrated', the conditional logit fitted on rig captures (pipeline/measure/choice.json, `benchmarks/measure_rig.py --fit-choice`), or 'weighted', the hand-set weights below.", choices=("calibrated", "weighted"))
    range_rule: bool = option(True, "A candidate measured with shape parameters out of their ranges loses to any that fits (profile residual under max_rms_mm) within them (`candidate_order`).")
    review: str = option("calibrated", "How a product measured among the classifier's candidates is sent to review: 'calibrated', where the logistic model fitted on rig captures (pipeline/measure/review.py, review.json, `benchmarks/measure_rig.py --fit-review`) gives a probability of a wrong model of at least its threshold (the rules below then only warn), or 'rules', where any rule sends it (a residual over max_rms_mm, an uncertainty over max_uncertainty_mm, a parameter out of range, a choice probability under review_choice_p). A product measured as one given archetype is always weighed by the rules.", choices=("calibrated", "rules"))
    no_fit_mm: float = option(5.0, "Measured among the classifier's candidates, a product whose chosen archetype fits its front/side profiles or its top outline worse than this (mm RMS) is not catalogable: no archetype of the catalog describes it (a toy car, a star-shaped box). Its measurements stay for the operator, no model is built and the job goes to review. Set from the catalogable products of calibration seeds 611 and 612 (docs/noncatalogable.md). 0: off.", min=0.0)
    review_file: str = option("", "The calibrated review's model (empty: the shipped pipeline/measure/review.json).")
    review_p: float = option(0.0, "With the calibrated review, the probability of a wrong model from which the product needs review (0: the review model's own threshold, set to send at least 90% of its calibration products' wrong models).", min=0.0, max=1.0)
    review_choice_p: float = option(0.8, "With the rules review and the calibrated choice, a product whose chosen candidate's probability (`choice_probability`) is under this needs review.", min=0.0, max=1.0)
    choice_file: str = option("", "The calibrated choice's weights (empty: the shipped pipeline/measure/choice.json).")
    prune_candidates: bool = option(True, "With the calibrated choice, measure a candidate only while a perfect fit could still make it the choice (`measure_candidates_pruned`): the same choice as measuring every candidate, in a fraction of the time.")
    verify_candidates: bool = option(True, "Measure each of the classifier's candidate archetypes and keep the one whose model fits the silhouettes best (`choose_candidate`).")
    fit_weight_per_mm: float = option(20.0, "Choosing among the classifier's candidates (`choose_candidate`): each scores ln(probability) - this x its front/side profile residual (mm RMS) - `top_weight_per_mm` x its top outline residual; a profile fit 0.1 mm worse costs a factor e^2 = 7.4 in the classifier's odds. Set on exact views and on reconstructions (docs/classifier.md, section The station's choice).", min=0.0, max=1000.0)
    require_features: bool = option(True, "Choosing among the candidates, leave out those whose measured parameters do not show the features that tell their archetype from its neighbours (the catalog's sampling predicate: bulges, domes, tapers of at least max(3 mm, 2%)), unless none does.")
    feature_release_mm: float = option(1.0, "With require_features, the candidates whose features do not show are left out only when one that shows them fits within this much of the best fit (its residual weighed as in the choice, in mm of profile residual): a fit worse by more than that says the features are there, measured under the catalog's size.", min=0.0, max=100.0)
    feature_scale: float = option(1.0, "With require_features, the share of the catalog's visible size (max(3 mm, 2% of the largest size)) a measured feature must reach: below 1 leaves a margin for measurement error.", min=0.0, max=2.0)
    min_candidate_p: float = option(0.01, "Choosing among the candidates, the classifier's probability of a candidate counts as at least this much: its odds are a prior, not a veto (a tube whose top outline passed the rotational test got p = 0 outside families 04/05, yet fit 0.15 mm RMS against 0.33 for the best bottle). At 0.01 a candidate the classifier ruled out needs a profile residual better by 0.23 mm than a candidate of probability 1 to win.", min=1e-6, max=0.5)
    workers: int = option(2, "Candidate archetypes measured side by side in this many worker processes (1: one after the other in the stage's own process). The fits are interpreted Python over numpy, which threads would not run side by side.", min=1, max=16)
    top_weight_per_mm: float = option(3.0, "The same for the top outline's residual (mm RMS), which is noisier than the profiles' (about 0.1 mm for the right archetype on exact views, 0.4 at worst): a candidate whose top outline cannot be compared takes the worst residual of the others.", min=0.0, max=1000.0)


def _archetype(code: str):
    import catalog

    try:
        return catalog.get(code)
    except catalog.UnknownArchetype as exc:
        raise UnmeasurableError(str(exc)) from exc


def is_round(top: View, F: Profile, S: Profile, cfg: MeasureConfig) -> tuple[bool, float]:
    """Whether the top outline is a circle and the front and side profiles agree."""
    r = top_radial(top, TOP_ANGLES)
    spread = float(np.std(r) / max(np.mean(r), 1e-9))
    zq = F.z[(F.z > F.z_bottom + 1) & (F.z < F.z_top - 1)]
    agree = float(np.median(np.abs(F.at(zq) - S.at(zq)))) if zq.size else np.inf
    return spread < cfg.round_circle_tolerance and agree < 0.3, spread


def corner_radius_initial(top: View, blob: np.ndarray, a: float, b: float) -> float:
    """Radius of a rounded corner from the top outline: along the ray to the corner (a, b) of
    the bounding rectangle the outline stops short of it; for a corner of radius r centred at
    (a - r, b - r) that ray meets the arc where (a - r + r cos t, b - r + r sin t) lies on it."""
    th = np.arctan2(b, a)
    rho = float(top_radial(top, np.array([th]), blob)[0])
    c, s_ = np.cos(th), np.sin(th)
    # solve |rho_r * (c, s) - (a - r, b - r)| = r for r by bisection over (0, min(a, b))
    def f(r):
        cx, cy = a - r, b - r
        # the ray's far intersection with the circle
        B = cx * c + cy * s_
        C = cx * cx + cy * cy - r * r
        D = max(B * B - C, 0.0)
        return B + np.sqrt(D) - rho
    lo, hi = 1e-3, min(a, b) - 1e-3
    if f(lo) * f(hi) > 0:
        return max(1.0, 0.1 * min(a, b))
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if f(lo) * f(mid) <= 0:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


#: A hull's roof over a flat top narrows by more than this many mm of half-size per mm of height
#: (no catalog wall is flatter than about 1.6).
ROOF_SLOPE = 3.0
ROOF_RIM_MM = 0.3  # a row this much narrower than the rows 1-2 mm under it is still roof


FLAT_TOPMOST = ("shoulder, neck and cap", "tapered lid")
"""Second levels other than "flat top..." whose topmost face is flat too (a cap's top, a tapered
lid's top), under which a hull's roof stands as well. Not a dome or an arched lid (round all the way
up), nor a cone (its wall can be steeper than `ROOF_SLOPE`), a tube's crimp or a pouch's seal."""


def _flat_topped(arch) -> bool:
    """Archetypes whose topmost face is flat (the catalog's second level says "flat top", or a cap
    or a tapered lid ends them)."""
    return arch.second_level.startswith("flat top") or arch.second_level in FLAT_TOPMOST


def roof_start(P: Profile) -> float:
    """Height of the rim of a flat top under a hull's roof: walking down from the top row while
    the half-size grows faster than `ROOF_SLOPE` over the millimetre below; the top edge where
    there is no roof. A roof lower than a millimetre counts too (its rows are a fraction of the
    width under them, and a residual on them would favour an archetype with a rounded top)."""
    z, h = P.z, P.half
    k = max(1, int(round(1.0 / P.mm_per_px)))
    i = len(z) - 1
    while i - k >= 0 and (h[i - k] - h[i]) > ROOF_SLOPE * max(z[i] - z[i - k], 1e-9):
        i -= 1
    if i == len(z) - 1:  # the top row is as wide as the rows under it: no roof
        return P.z_top
    # the roof's foot widens more slowly than ROOF_SLOPE over the millimetre below it: on down
    # to the first row as wide as the rows under it (the rim)
    while i - 2 * k >= 0 and h[i] < np.median(h[i - 2 * k:i - k + 1]) - max(ROOF_RIM_MM, 0.02 * h[i]):
        i -= 1
    return float(z[i] + P.mm_per_px / 2)


def _below(P: Profile, zr: float) -> Profile:
    """The profile's rows up to height ``zr``, its top at ``zr``."""
    import dataclasses

    keep = P.z <= zr
    return dataclasses.replace(P, z=P.z[keep], half=P.half[keep], raw_half=P.raw_half[keep], centre=P.centre[keep],
                               left=P.left[keep], right=P.right[keep], z_top=float(zr),
                               rows=P.rows[keep] if len(P.rows) == len(P.z) else P.rows)


def revolve_profile(F: Profile, S: Profile | None, tol: float = 0.05, max_points: int = 40) -> np.ndarray:
    """(m, 2) (radius, z) points for `catalog.revolve`, base to top: the half-front profile
    (mean with the half-side one), simplified (Douglas-Peucker) to within ``tol`` mm."""
    r = F.half.copy()
    if S is not None:
        r = 0.5 * (r + S.at(F.z))
    z = F.z - F.z_bottom
    pts = np.column_stack([np.r_[r[0], r, r[-1]], np.r_[0.0, z, F.height]])
    pts[:, 0] = np.maximum(pts[:, 0], 0.2)
    eps = tol
    while True:
        c = cv2.approxPolyDP(pts.astype(np.float32).reshape(-1, 1, 2), eps, False).reshape(-1, 2).astype(float)
        if len(c) <= max_points:
            break
        eps *= 1.5
    c[0, 1], c[-1, 1] = 0.0, F.height
    keep = np.r_[True, np.diff(c[:, 1]) > 1e-6]  # z must rise
    return c[keep]


def top_rim(F: Profile, S: Profile | None, cfg: "MeasureConfig") -> dict[str, float] | None:
    """A rolled rim round the top of a rotational product (a can's double seam): a band at the
    top whose radius stands out from the wall below it by at least ``rim_min_mm`` and falls
    again at the very top (the rim's rounded crest). The silhouettes cannot see inside the
    rim; a rim stands round a lid recessed into it, modeled as deep as the rim band is tall
    (where the end panel meets the seam's inner wall). None where the top has no rim."""
    r = F.half.copy()
    if S is not None:
        r = 0.5 * (r + S.at(F.z))
    z = F.z - F.z_bottom
    H = F.height
    band_max = min(cfg.rim_max_mm, 0.15 * H)
    below = (z > H - 2.5 * band_max) & (z < H - band_max)
    top = z > H - band_max
    if below.sum() < 5 or top.sum() < 5:
        return None
    wall = float(np.median(r[below]))
    rt, zt = r[top], z[top]
    k = int(np.argmax(rt))
    crest = float(rt[k])
    if crest - wall < cfg.rim_min_mm:
        return None
    # the crest must fall again before the top edge (a flared or widening top does not)
    end = rt[zt > zt[k]]
    if end.size < 2 or crest - float(np.min(end[:-1])) < 0.25 * cfg.rim_min_mm:
        return None
    out = np.flatnonzero(r[:np.flatnonzero(top)[0] + k] <= wall + 0.5 * (crest - wall))
    z0 = float(z[out[-1]]) if out.size else H - band_max
    depth = H - z0
    if depth < 1.0 or depth >= band_max:
        return None
    inner = wall - (crest - wall)
    if inner <= 0.2 * wall:
        return None
    return {"wall_radius_mm": wall, "crest_radius_mm": crest, "inner_radius_mm": inner, "depth_mm": depth}


def recessed_lid(profile: np.ndarray, rim: dict[str, float]) -> np.ndarray:
    """The revolve profile with its top end turned into a lid recessed inside ``rim``: from the
    top edge in to the rim's inner radius, down by the rim's depth, then the lid to the axis."""
    p = np.asarray(profile, float)
    H = float(p[-1, 1])
    ri = rim["inner_radius_mm"]
    # the top rows of the silhouette close in over the rim's crest: the profile ends at the
    # last point outside the lid's radius, taken up to the top edge
    k = np.flatnonzero(p[:, 0] > ri + 0.1)
    if ri <= 0.2 or k.size == 0 or H - rim["depth_mm"] <= p[0, 1]:
        return p
    p = p[: k[-1] + 1]
    if p[-1, 1] < H - 1e-6:
        p = np.vstack([p, [[p[-1, 0], H]]])
    return np.vstack([p, [[ri, H], [ri, H - rim["depth_mm"]]]])


def _check_ranges(arch, params: dict[str, float]) -> dict[str, str]:
    """Parameter -> why it violates its range or constraint (none: in range)."""
    out = {}
    for p in arch.params:
        v = params[p.name]
        if v < p.min or v > p.max:
            out[p.name] = f"{p.name} = {v:.3f} {p.unit} is out of its range [{p.min:g}, {p.max:g}] {p.unit}"
    for p in arch.params:
        if p.name in out:
            continue
        v = params[p.name]
        try:
            if p.lo is not None and v < p.lo.fn(params) - 1e-6:
                out[p.name] = f"{p.name} = {v:.3f} {p.unit} breaks its constraint: {p.lo.text} (>= {p.lo.fn(params):.3f})"
            elif p.hi is not None and v > p.hi.fn(params) + 1e-6:
                out[p.name] = f"{p.name} = {v:.3f} {p.unit} breaks its constraint: {p.hi.text} (<= {p.hi.fn(params):.3f})"
        except KeyError:
            pass
    return out


def _one_blas_thread():
    """Small dense least-squares problems run hundreds of times faster on one BLAS thread
    than on a machine whose cores are busy."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(1, user_api="blas")


#: Archetypes whose own top can narrow as steeply as a hull's roof over a flat top: a tapered lid
#: rising to a ridge a few mm deep.
LOW_LIDS = ("020103",)


def measure(views: dict[str, View], code: str, config: MeasureConfig | None = None,
            rotational: bool | None = None) -> dict[str, Any]:
    """Measure archetype ``code`` on loaded views (front, right, top). Returns the
    measurements document (see the module docstring)."""
    with _one_blas_thread():
        doc = _measure(views, code, config, rotational)
        if code in LOW_LIDS and doc.get("roof_cut_mm") and any(not m["in_range"] for m in doc["measurements"]):
            # what looked like a hull's roof over the flat top may be the product's own low lid (a
            # tapered lid rising to a ridge): measured without the cut, it is kept where it fits
            # within the ranges
            alt = _measure(views, code, config, rotational, roof_cut=False)
            if all(m["in_range"] for m in alt["measurements"]):
                alt["warnings"].append(f"a {doc['roof_cut_mm']:.1f} mm narrowing over the top measured as the "
                                       f"product's own (cut as a hull's roof, archetype {code} was out of its ranges)")
                doc = alt
        return doc


def _measure(views: dict[str, View], code: str, config: MeasureConfig | None,
             rotational: bool | None, roof_cut: bool = True) -> dict[str, Any]:
    cfg = config or MeasureConfig()
    arch = _archetype(code)
    t0 = time.perf_counter()
    for name in ("front", "right"):
        if name not in views:
            raise UnmeasurableError(f"archetype {code} is measured on the front and right views; the '{name}' view is missing")
    blobs = {name: product_blob(v) for name, v in views.items()}
    F = vertical_profile(views["front"], cfg.median_px, blobs["front"])
    S = vertical_profile(views["right"], cfg.median_px, blobs["right"])
    if abs(F.height - S.height) > 2.0:
        raise UnmeasurableError(f"the front view is {F.height:.1f} mm tall and the right view {S.height:.1f} mm: "
                                "expected the same product in both (views disagree)")
    D = vertical_profile(views["front_right"], cfg.median_px, blobs["front_right"]) if "front_right" in views else None
    # measure in the model's frame: base on z = 0
    zb = F.z_bottom
    for P in (F, S) if D is None else (F, S, D):
        P.z = P.z - zb
        P.z_top, P.z_bottom = P.z_top - zb, P.z_bottom - zb
    reasons: list[str] = []
    warnings: list[str] = []
    roof_mm = 0.0
    if _flat_topped(arch) and roof_cut:
        zr = max(roof_start(F), roof_start(S))
        if zr < F.z_top - 0.5:
            roof_mm = F.z_top - zr
            warnings.append(f"a {F.z_top - zr:.1f} mm roof stands over the flat top (the reconstruction's, where no "
                            f"camera looks along the top): the top is measured at its rim, {zr:.1f} mm")
            F, S = _below(F, zr), _below(S, zr)
    top = views.get("top")
    round_ = False
    spread = None
    if top is not None and arch.can_rotate:
        round_, spread = is_round(top, F, S, cfg)
    if rotational is None:
        rotational = bool(round_)
    elif rotational and not arch.can_rotate:
        raise UnmeasurableError(f"archetype {code} ({arch.name}) has no rotational development")
    off = float(np.median(F.centre)), float(np.median(S.centre))
    if max(abs(off[0]), abs(off[1])) > 2.0:
        warnings.append(f"the silhouettes are off the Z axis by ({off[0]:.2f}, {off[1]:.2f}) mm: the product is not symmetric about its axis")

    t1 = time.perf_counter()
    fr, sr = _rows(F), _rows(S)

    def cost(p):
        q = arch.circular(p) if rotational else p
        try:
            r = profile_residual(arch, q, F, S, rotational, fr, sr)
        except Exception:
            return np.inf
        return float(np.sum(np.sqrt(1 + (r / 0.15) ** 2) - 1))

    ini: Initial = measure_initial(arch, F, S, cost)
    start = arch.defaults()
    start.update(ini.values)
    if rotational:
        start = arch.circular(start)
    top_names = [p.name for p in arch.params if p.view.value == "top"]
    free = [p.name for p in arch.params if p.name not in top_names
            and not (rotational and p.name.startswith("depth_"))]
    fit = refine(arch, start, free, F, S, rotational, cfg.max_nfev)
    if fit.rms_mm > 0.08 and (arch.family == "05" or any(k.startswith("z_") for k in free)):
        # stations of a smooth loft are weak features: also start from stations spread evenly
        # and from the strongest slope changes of the profiles
        from pipeline.measure.families import combined_changes, smooth_station_search, step_px, top_half

        zn = sorted((k for k in free if k.startswith("z_")), key=lambda k: int(k[2:]))
        if zn:
            bt = fit.params["height"] - sum(fit.params.get(k, 0.0) for k in ("dome_height", "shoulder_height", "neck_height", "cap_height", "cone_height"))
            starts = [("evenly spread stations", list(np.linspace(0, bt, len(zn) + 2)[1:-1]))]
            ch = combined_changes(F, S, step_px(code), 6.0, bt - 6.0, thresh=0.01)
            ch = sorted(z for z, _ in sorted(ch, key=lambda t: -t[1])[: len(zn)])
            if len(ch) == len(zn):
                starts.append(("strongest slope changes", ch))
            # and from the best of a coarse grid of station heights (sizes read there); a
            # smooth body's stations are searched on the profiles instead (below)
            best, best_c = None, np.inf
            for combo in ([] if arch.family == "05" else itertools.combinations(np.linspace(6.0, bt - 6.0, 14), len(zn))):
                trial = dict(fit.params)
                for k, z in zip(zn, combo):
                    trial[k] = float(z)
                    trial[f"width_{k[2:]}"] = 2 * float(F.at(z))
                    trial[f"depth_{k[2:]}"] = 2 * float(S.at(z))
                c = cost(trial)
                if c < best_c:
                    best, best_c = list(combo), c
            if best is not None:
                starts.append(("the best of a coarse grid of stations", best))
            if arch.family in ("04", "05"):
                # the body is a PCHIP (05) or straight walls (04) through its stations: search the
                # station heights on the profiles themselves (no model built, every set of a grid
                # and then each station on finer steps), then refine from there
                zs_, _ = smooth_station_search(F, S, bt, len(zn), linear=arch.family == "04")
                if len(zs_) == len(zn):
                    starts.append(("the station heights that best interpolate the profiles", zs_))
            alts = []
            for how, zs in starts:
                alt = dict(fit.params)
                for k, z in zip(zn, zs):
                    alt[k] = float(z)
                    alt[f"width_{k[2:]}"] = 2 * float(F.at(z))
                    alt[f"depth_{k[2:]}"] = 2 * float(S.at(z))
                if rotational:
                    alt = arch.circular(alt)
                alts.append((cost(alt), how, alt))
                if how.startswith("the station heights"):
                    # and the end profiles read on the silhouettes too (the first fit may have
                    # left them far off with the stations)
                    last = len(zn) + 1
                    alt = dict(alt)
                    alt["width_0"], alt["depth_0"] = 2 * float(F.at(0.3)), 2 * float(S.at(0.3))
                    alt[f"width_{last}"], alt[f"depth_{last}"] = 2 * top_half(F, bt), 2 * top_half(S, bt)
                    if rotational:
                        alt = arch.circular(alt)
                    alts.append((cost(alt), how + " (end profiles read there)", alt))
            alts.sort(key=lambda t: t[0])
            for _, how, alt in alts[:2]:  # refine from the two most promising starts
                fit2 = refine(arch, alt, free, F, S, rotational, cfg.max_nfev)
                if fit2.rms_mm < fit.rms_mm:
                    fit = fit2
                    for k in zn:
                        ini.trace[k]["feature"] = ini.trace[k]["feature"].split("; refined from")[0] + f"; refined from {how}"
    if 0.08 < fit.rms_mm < 4.0 and arch.family in ("04", "05") and any(k.startswith("z_") for k in free):
        # (up to a fit 4 mm RMS off: a real product's hull, the YCB mustard bottle's say, can leave
        # the first fit with its shoulder twice too tall and every station below it misplaced)
        fit = _apical_and_stations(arch, fit, free, F, S, rotational, cfg, cost, ini)
    if arch.family == "01":
        fit = _held_seals(arch, fit, free, F, S, rotational, cfg, warnings)
    params = dict(fit.params)
    top_fit = {}
    for name in top_names:
        if rotational:
            params[name] = 2.0 if name == "squareness" else params[name]
            continue
        if name == "squareness" and D is not None:
            # the diagonal view sees every section's shape; the top outline only the widest
            x0 = 3.0
            v, rms, u = refine_diagonal(arch, params, name, D, DIAGONAL, x0)
            params[name] = v
            top_fit[name] = {"rms_mm": rms, "uncertainty": u, "view": "front_right"}
            ini.set(name, x0, "front_right", "section exponent fitted to the diagonal view's half-profile")
            continue
        if top is None:
            reasons.append(f"{name} is measured on the top view, which is missing; left at its default {params[name]:g}")
            continue
        angles = TOP_ANGLES
        if name == "squareness":
            x0 = 3.0
        else:  # a rounded corner: rays packed over the four corners, where the radius shows
            a, b = params["width"] / 2, params["depth"] / 2
            rmax = min(a, b)
            x0 = corner_radius_initial(top, blobs["top"], a, b)
            q = np.linspace(np.arctan2(b - rmax, a), np.arctan2(b, a - rmax), 60)
            angles = np.concatenate([q, np.pi - q, np.pi + q, -q])
        r = top_radial(top, angles, blobs["top"])
        v, rms, u = refine_top(arch, params, name, r, angles, x0)
        params[name] = v
        top_fit[name] = {"rms_mm": rms, "uncertainty": u}
        ini.set(name, x0, "top", "section shape fitted to the top outline radius (180 rays)")
    if rotational:
        params = arch.circular(params)
    t2 = time.perf_counter()

    bad = _check_ranges(arch, params)
    records = []
    for p in arch.params:
        tr = ini.trace.get(p.name, {"view": p.view.value, "feature": "refinement only (no direct feature)"})
        if rotational and p.name.startswith("depth_"):
            tr = {"view": "front", "feature": f"circular section: equal to width_{p.name[6:]}"}
        u = fit.uncertainty.get(p.name, top_fit.get(p.name, {}).get("uncertainty"))
        rec = {"name": p.name, "value": round(params[p.name], 4), "unit": p.unit, "view": tr["view"], "feature": tr["feature"],
               "initial": round(ini.values.get(p.name, start.get(p.name, p.default)), 4),
               "uncertainty": None if u is None or not np.isfinite(u) else round(u, 4),
               "min": p.min, "max": p.max, "in_range": p.name not in bad}
        if "z_mm" in tr:
            rec["z_mm"] = tr["z_mm"]
        if p.name in bad:
            rec["violation"] = bad[p.name]
            reasons.append(bad[p.name])
        if u is not None and (not np.isfinite(u) or u > cfg.max_uncertainty_mm):
            reasons.append(f"{p.name} cannot be measured reliably from these views (uncertainty {u:.2f} {p.unit})")
        records.append(rec)
    if fit.rms_mm > cfg.max_rms_mm:
        reasons.append(f"archetype {code} does not fit the silhouettes: residual {fit.rms_mm:.2f} mm RMS "
                       f"(expected under {cfg.max_rms_mm:g} mm)")
    doc = {
        "archetype": code, "name": arch.name, "family": arch.family, "rotational": bool(rotational),
        "top_outline_spread": spread, "units": "mm", "mm_per_px": F.mm_per_px, "step_px": _step(code),
        "parameters": {k: round(float(v), 4) for k, v in params.items()},
        "measurements": records,
        "refinement": {"method": "scipy.optimize.least_squares (trf, soft_l1) over the front/side profiles",
                       "free": fit.free, "rms_mm": round(fit.rms_mm, 4), "p95_mm": round(fit.p95_mm, 4),
                       "max_mm": round(fit.max_mm, 4), "nfev": fit.nfev, "converged": fit.success,
                       "message": fit.message, "top": top_fit},
        "silhouette": {"height_front_mm": round(F.height, 3), "height_side_mm": round(S.height, 3),
                       "centre_offset_mm": [round(off[0], 3), round(off[1], 3)], "rows_front": int(len(F.z))},
        "needs_review": bool(reasons), "review_reasons": reasons, "warnings": warnings + ini.notes, "roof_cut_mm": round(roof_mm, 3),
        "timings_s": {"profiles": round(t1 - t0, 4), "fit": round(t2 - t1, 4)},
    }
    if rotational:
        prof = revolve_profile(F, S, cfg.profile_tolerance_mm, cfg.profile_max_points)
        rim = top_rim(F, S, cfg) if cfg.recessed_lid else None
        if rim is not None and arch.family in ("04", "05"):
            prof = recessed_lid(prof, rim)
            doc["rim"] = {k: round(v, 3) for k, v in rim.items()}
            doc["warnings"].append(f"a rim stands {rim['crest_radius_mm'] - rim['wall_radius_mm']:.2f} mm proud round the top: "
                                   f"the lid is modeled recessed {rim['depth_mm']:.1f} mm inside it (the views cannot see into the rim)")
        doc["profile"] = prof.round(4).tolist()
    doc["_profiles"] = (F, S)
    return doc


#: A pouch's seal bands are the thinnest thing a station measures: on a visual hull the band
#: above the filled body is lost in the tents the body's outline casts, so the fit can run its
#: height down to nothing and its thickness past any film's. Fitted out of their range, they are
#: held at the nearest end of it and the rest fitted again, where that fits about as well.
SEALS = ("seal_height", "seal_thickness")
SEAL_HOLD_TOLERANCE = 0.1   # share of the residual the held fit may add...
SEAL_HOLD_MARGIN_MM = 0.05  # ...and mm


def _held_seals(arch, fit, free, F, S, rotational, cfg, warnings):
    """A pouch whose seal bands were fitted out of their catalog ranges, fitted again with them
    held at the ranges' nearest ends (see `SEALS`); kept where its residual stays within
    `SEAL_HOLD_TOLERANCE` and `SEAL_HOLD_MARGIN_MM` of the free fit's, with a warning."""
    schema = {p.name: p for p in arch.params}
    held = {k: min(max(fit.params[k], schema[k].min), schema[k].max) for k in SEALS
            if k in fit.params and not schema[k].min <= fit.params[k] <= schema[k].max}
    if not held:
        return fit
    start = {**fit.params, **held}
    fit2 = refine(arch, start, [k for k in free if k not in held], F, S, rotational, cfg.max_nfev)
    if fit2.rms_mm > fit.rms_mm * (1 + SEAL_HOLD_TOLERANCE) + SEAL_HOLD_MARGIN_MM:
        return fit
    for k, v in held.items():
        warnings.append(f"{k} fitted to {fit.params[k]:.2f} mm, out of its range [{schema[k].min:g}, {schema[k].max:g}] mm: "
                        f"the views cannot show the seal band (a visual hull's tents hide it), held at {v:g} mm")
    return fit2


def _apical_and_stations(arch, fit, free, F, S, rotational, cfg, cost, ini):
    """Last resort for a bottle that still fits poorly: the apical part's height and the
    body's stations placed together (the stations are searched on the profiles below each
    candidate height of the apical part), refined from the best; kept where it fits better.
    (A linear bottle's straight shoulder looks like one more profile: the first fit can spend a
    station on it and leave the body one short.)"""
    from catalog.families._common import top_total
    from catalog.families.bottles import CURVED_TOPS, LINEAR_TOPS
    from pipeline.measure.families import smooth_station_search, top_half

    linear = arch.family == "04"
    top = (LINEAR_TOPS if linear else CURVED_TOPS)[int(arch.code[4:6])]
    name = {"dome": "dome_height", "cone": "cone_height", "neck_cap": "shoulder_height"}.get(top)
    if name is None:
        return fit
    zn = sorted((k for k in free if k.startswith("z_")), key=lambda k: int(k[2:]))
    H = fit.params["height"]
    rest = top_total(top, fit.params) - fit.params[name]
    best, best_c = None, cost(fit.params)
    for c in np.linspace(4.0, max(4.5, 0.35 * H), 12):
        p = dict(fit.params)
        p[name] = float(c)
        bt = H - rest - c
        zs, _ = smooth_station_search(F, S, bt, len(zn), n_grid=12, linear=linear)
        if len(zs) != len(zn):
            continue
        for k, z in zip(zn, zs):
            p[k] = float(z)
        for j, z in [(int(k[2:]), z) for k, z in zip(zn, zs)] + [(0, 0.3)]:
            p[f"width_{j}"] = 2 * float(F.at(min(z, H - 0.3)))
            p[f"depth_{j}"] = 2 * float(S.at(min(z, H - 0.3)))
        p[f"width_{len(zn) + 1}"], p[f"depth_{len(zn) + 1}"] = 2 * top_half(F, bt), 2 * top_half(S, bt)
        if rotational:
            p = arch.circular(p)
        v = cost(p)
        if v < best_c:
            best, best_c = p, v
    if best is None:
        return fit
    fit2 = refine(arch, best, free, F, S, rotational, cfg.max_nfev)
    if fit2.rms_mm >= fit.rms_mm:
        return fit
    for k in zn + [name]:
        if k in ini.trace:
            ini.trace[k]["feature"] = ini.trace[k]["feature"].split("; refined from")[0] + \
                "; refined from the apical height and stations placed together"
    return fit2


def _step(code: str) -> int:
    from pipeline.measure.families import step_px

    return step_px(code)


def top_outline_rms(views: dict[str, View], code: str, doc: dict[str, Any]) -> float | None:
    """RMS difference (mm) between the top view's outline radius and that of the model measured
    as ``code`` (``doc``), along `TOP_ANGLES`; None without a top view or model outline."""
    from pipeline.measure.shapes import make_shape, polygon_radial, ring_polygons

    top = views.get("top")
    if top is None:
        return None
    try:
        measured = top_radial(top, TOP_ANGLES)
        if doc.get("profile"):  # revolved: a circle of the profile's largest radius
            model = np.full(len(TOP_ANGLES), max(r for r, _ in doc["profile"]))
        else:
            polys = ring_polygons(make_shape(_archetype(code), doc["parameters"], bool(doc.get("rotational"))))
            if not polys:
                return None
            model = polygon_radial(polys, TOP_ANGLES)
    except Exception:  # an outline that cannot be compared does not decide
        return None
    ok = np.isfinite(measured) & np.isfinite(model)
    return float(np.sqrt(np.mean((model[ok] - measured[ok]) ** 2))) if ok.any() else None


NESTED_TOLERANCE = 0.1
NESTED_MARGIN_MM = 0.005
"""A simpler archetype whose profile residual is within 10% + 0.005 mm of a more complex one's fits
as well: nested fits of the same silhouettes end that far apart (a 4-profile bottle fitted as 4 and
as 5 profiles: 0.0242 and 0.0230 mm RMS)."""
NESTED_TOP_MARGIN_MM = 0.05
"""...and whose top outline residual is within 10% + 0.05 mm of its own: the sections must fit as
well (a one-profile bottle's ellipse is not a five-profile bottle's superellipse, though the
profiles of both fit)."""


def _legacy_scores(fits: list[dict[str, Any]], ok: list[int], cfg: MeasureConfig) -> dict[int, float]:
    """The hand-weighted score (``choice = "weighted"``) of the candidates it considers."""
    import math

    def prof(i: int) -> float:
        return fits[i].get("profile_rms_mm", fits[i]["rms_mm"])

    def worst_top_of(idx: list[int]) -> float:
        tops = [fits[i]["top_rms_mm"] for i in idx if fits[i].get("top_rms_mm") is not None]
        return max(tops) if tops else 0.0

    def misfit(i: int, worst_top: float) -> float:
        top = fits[i].get("top_rms_mm")
        return cfg.fit_weight_per_mm * prof(i) + cfg.top_weight_per_mm * (worst_top if top is None else top)

    if cfg.require_features:
        # an archetype whose measured features would not show (a bulging box measured with
        # bulges of 1 mm: the tents of a hull) is what its simpler neighbour is, unless every
        # neighbour that shows its own fits far worse
        shown = [i for i in ok if fits[i].get("shows_features") is not False]
        if shown:
            w = worst_top_of(ok)
            if min(misfit(i, w) for i in shown) <= min(misfit(i, w) for i in ok) + cfg.fit_weight_per_mm * cfg.feature_release_mm:
                ok = shown
    worst_top = worst_top_of(ok)
    return {i: math.log(max(fits[i].get("p", 0.0), cfg.min_candidate_p)) - misfit(i, worst_top) for i in ok}


def candidate_scores(fits: list[dict[str, Any]], cfg: MeasureConfig) -> dict[int, float]:
    """Candidate index -> score under ``cfg.choice``, for the candidates the choice considers."""
    ok = [i for i, f in enumerate(fits) if "rms_mm" in f and not f.get("error")]
    if cfg.choice == "calibrated":
        from pipeline.measure.choice import load_choice

        model = load_choice(cfg.choice_file)
        if model is not None:
            sc = model.scores(fits)
            return {i: sc[i] for i in ok if sc[i] is not None}
    return _legacy_scores(fits, ok, cfg)


def _profile_rms(fit: dict[str, Any]) -> float:
    return fit.get("profile_rms_mm", fit["rms_mm"])


def _shape_bad(fit: dict[str, Any]) -> int:
    """How many of a candidate's shape parameters were measured out of range."""
    from pipeline.measure.choice import out_of_range

    if "shape_out_of_range" in fit:
        return int(fit["shape_out_of_range"])
    try:
        return out_of_range(fit["archetype"], fit.get("measured") or {})[0]
    except Exception:  # noqa: BLE001 - an unknown archetype is as bad as out of range
        return 1


def _fitting(fits: list[dict[str, Any]], idx, cfg: MeasureConfig) -> list[int]:
    """The candidates of ``idx`` that fit (profile residual under ``max_rms_mm``) within their ranges."""
    return [i for i in idx if _shape_bad(fits[i]) == 0 and _profile_rms(fits[i]) <= cfg.max_rms_mm]


def _nested(code: str, other: str) -> bool:
    """Whether ``code`` is of ``other``'s family and second level (Occam's rule compares them)."""
    return code[:2] == other[:2] and code[4:] == other[4:]


def candidate_order(fits: list[dict[str, Any]], cfg: MeasureConfig) -> list[int]:
    """The measured candidates' indices, the one to keep first, then by score.

    Scores come from the calibrated choice (`pipeline.measure.choice`, ``choice =
    "calibrated"``) or the hand-weighted one (``"weighted"``: ln max(p, min_candidate_p) -
    fit_weight_per_mm x profile residual - top_weight_per_mm x top residual, with
    `require_features`). Then two rules:

    - with ``range_rule``, a candidate measured with shape parameters outside their ranges or
      constraints loses to any that fits (profile residual under ``max_rms_mm``) within them (a
      five-profile bottle whose twelve parameters are out of range fits a pouch's hull, yet is
      no bottle);
    - Occam's rule: an archetype with more parameters can fit whatever a simpler one of the same
      family and apical part fits (a 5-profile bottle with one profile on the line through its
      neighbours is a 4-profile bottle), so among the candidates of the best one's family and
      second level whose profile and top residuals are no larger than its own (within the
      refinement's own scatter, `NESTED_TOLERANCE`, `NESTED_MARGIN_MM`, `NESTED_TOP_MARGIN_MM`),
      the one with the fewest parameters is kept.
    """
    scores = candidate_scores(fits, cfg)
    if not scores:
        return []

    def prof(i: int) -> float:
        return _profile_rms(fits[i])

    pool = list(scores)
    if cfg.range_rule and _fitting(fits, pool, cfg):
        pool = [i for i in pool if _shape_bad(fits[i]) == 0]
    k = max(pool, key=lambda i: (scores[i], -fits[i].get("parameters", 0)))
    code = fits[k]["archetype"] or ""
    limit = prof(k) * (1 + NESTED_TOLERANCE) + NESTED_MARGIN_MM
    top_k = fits[k].get("top_rms_mm")

    def top_as_good(i: int) -> bool:
        t = fits[i].get("top_rms_mm")
        return top_k is None or (t is not None and t <= top_k * (1 + NESTED_TOLERANCE) + NESTED_TOP_MARGIN_MM)

    near = [i for i in pool if _nested(fits[i]["archetype"] or "", code) and prof(i) <= limit and top_as_good(i)]
    k = min(near, key=lambda i: (fits[i].get("parameters", 0), -scores[i]))
    return [k] + sorted((i for i in scores if i != k), key=lambda i: -scores[i])


def choice_reason(fits: list[dict[str, Any]], k: int, cfg: MeasureConfig) -> str:
    """Why candidate ``k`` was kept over the classifier's first choice ``fits[0]``, in words
    that match the numbers: a better fit, the range rule, Occam's rule or the calibrated score."""
    mine, theirs = fits[k], fits[0]
    rms = f"{mine['rms_mm']:.3f} against " + (f"{theirs['rms_mm']:.3f} mm RMS" if "rms_mm" in theirs
                                                else "unmeasurable")
    if "rms_mm" not in theirs or theirs.get("error"):
        return f"the classifier's {theirs['archetype']} could not be measured"
    if cfg.range_rule and _shape_bad(theirs) > 0 and _shape_bad(mine) == 0:
        return (f"the classifier's {theirs['archetype']} was measured with {_shape_bad(theirs)} shape "
                f"parameter(s) outside their ranges ({rms})")
    if (_nested(mine["archetype"] or "", theirs["archetype"] or "")
            and mine.get("parameters", 0) < theirs.get("parameters", 0) and _profile_rms(mine) >= _profile_rms(theirs)):
        return (f"it has fewer parameters than the classifier's {theirs['archetype']} and fits as well, "
                f"within the fit's scatter ({rms})")
    if mine["rms_mm"] < theirs["rms_mm"]:
        return f"it fits the silhouettes better than the classifier's {theirs['archetype']} ({rms})"
    return (f"the calibrated candidate choice scores it above the classifier's {theirs['archetype']} "
            f"(classifier probability, fit per view and complexity; {rms})")


def choice_probability(fits: list[dict[str, Any]], k: int, cfg: MeasureConfig) -> float | None:
    """The calibrated probability that candidate ``k`` is the product's archetype: the softmax of
    the choice's scores over the measured candidates (a candidate left unmeasured could not have
    outscored the choice with a perfect fit; its real share is smaller still, and left out). None
    without the calibrated choice."""
    import math

    from pipeline.measure.choice import load_choice

    model = load_choice(cfg.choice_file) if cfg.choice == "calibrated" else None
    if model is None:
        return None
    sc = model.scores(fits)
    if sc[k] is None:
        return None
    vals = [v for v in sc if v is not None]
    m = max(vals)
    return math.exp(sc[k] - m) / sum(math.exp(v - m) for v in vals)


def choose_candidate(fits: list[dict[str, Any]], cfg: MeasureConfig) -> int:
    """Index of the candidate archetype to keep (`candidate_order`'s first; 0 when none could
    be measured).

    ``fits``: per candidate ``{"archetype", "p" (classifier probability), "profile_rms_mm" (the
    refinement residual of the front/side profiles), "top_rms_mm" (`top_outline_rms`, None when
    the outline cannot be compared), "rms_mm" (both combined), "parameters" (count),
    "shows_features", "measured" (the parameters)}``, or ``{"error": ...}`` when it could not be
    measured."""
    order = candidate_order(fits, cfg)
    return order[0] if order else 0


def measure_candidate(views: dict[str, View], code: str, p: float, cfg: MeasureConfig,
                      rotational: bool | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """One candidate archetype measured: (measurements document, its entry for
    `choose_candidate`). The front/side profiles alone cannot tell an elliptical section from a
    box's rectangle: the top outline's residual is part of the comparison."""
    d = measure(views, code, cfg, rotational)
    prof_rms = d["refinement"]["rms_mm"]
    top_rms = top_outline_rms(views, code, d)
    rms = prof_rms if top_rms is None else float(np.hypot(prof_rms, top_rms))
    return d, {"archetype": code, "p": p, "rms_mm": round(rms, 4), "profile_rms_mm": prof_rms,
               "profile_p95_mm": d["refinement"]["p95_mm"], "profile_max_mm": d["refinement"]["max_mm"],
               "top_rms_mm": None if top_rms is None else round(top_rms, 4), "parameters": len(d["parameters"]),
               "out_of_range": sum(1 for m in d["measurements"] if not m["in_range"]),
               **dict(zip(("shape_out_of_range", "size_out_of_range"), _out_of_range(code, d["parameters"]))),
               "measured": {k: round(float(v), 4) for k, v in d["parameters"].items()},
               "shows_features": shows_features(code, d["parameters"], cfg.feature_scale)}


def _out_of_range(code: str, params: dict[str, float]) -> tuple[int, int]:
    from pipeline.measure.choice import out_of_range

    return out_of_range(code, params)


def shows_features(code: str, params: dict[str, float], scale: float = 1.0) -> bool | None:
    """Whether measured parameters show the features that tell archetype ``code`` from its catalog
    neighbours (its sampling predicate: a bulge, a dome, a taper of at least max(3 mm, 2%), that
    size times ``scale``); None for an archetype without one or parameters it cannot judge."""
    from catalog.params import visibility_scale

    acc = _archetype(code).schema.accept
    if acc is None:
        return None
    try:
        with visibility_scale(scale):
            return bool(acc.fn(params))
    except Exception:  # parameters outside what the predicate can read
        return None


#: Candidate errors that leave the other candidates to be compared (anything else is a fault).
_CANDIDATE_ERRORS = (MeasureError, ValueError, ArithmeticError)


def _candidate_task(views: dict[str, View], code: str, p: float, cfg: MeasureConfig, rotational: bool | None):
    """`measure_candidate` in a worker process: ("ok", (doc, entry)) or ("error", message) for
    an archetype these views cannot be measured as (an exception object need not survive the
    trip back)."""
    try:
        return "ok", measure_candidate(views, code, p, cfg, rotational)
    except _CANDIDATE_ERRORS as exc:
        return "error", f"{type(exc).__name__}: {exc}"


_POOL: Any = None
_POOL_WORKERS = 0
_POOL_LOCK = threading.Lock()


def _worker_pool(workers: int):
    """The process's pool of measurement workers (started once, kept for later jobs: a worker
    takes about a second to import the stage). Spawned, not forked: the station's process runs
    threads."""
    global _POOL, _POOL_WORKERS
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with _POOL_LOCK:
        if _POOL is None or _POOL_WORKERS != workers:
            if _POOL is not None:
                _POOL.shutdown(wait=False, cancel_futures=True)
            _POOL = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
            _POOL_WORKERS = workers
        return _POOL


def _drop_pool(pool) -> None:
    global _POOL
    with _POOL_LOCK:
        if _POOL is pool:
            _POOL = None
    pool.shutdown(wait=False, cancel_futures=True)


def measure_candidates(views: dict[str, View], codes: list[str], probs: dict[str, float], cfg: MeasureConfig,
                       rotational: bool | None = None, warn=None) -> tuple[list, list]:
    """Every candidate archetype of ``codes`` measured (`measure_candidate`), ``cfg.workers`` at a
    time in worker processes, the largest fits first: (documents, entries for
    `choose_candidate`), in the order of ``codes``. A candidate these views cannot be measured
    as gets document None and an entry with its ``error``. When the workers cannot run (a
    worker that died, a system without processes), the rest are measured here, one after the
    other, and ``warn`` says so."""
    out: list = [None] * len(codes)
    if cfg.workers > 1 and len(codes) > 1:
        from concurrent.futures.process import BrokenProcessPool

        def size(code: str) -> int:
            try:
                return len(_archetype(code).params)
            except Exception:  # noqa: BLE001 - an unknown code fails in its own task, as one after the other
                return 0

        # Largest first (the most parameters: the slowest fits), so that the two workers end together.
        order = sorted(range(len(codes)), key=lambda i: -size(codes[i]))
        pool = None
        try:
            pool = _worker_pool(min(cfg.workers, len(codes)))
            futs = {i: pool.submit(_candidate_task, views, codes[i], probs.get(codes[i], 0.0), cfg, rotational) for i in order}
            for i, fut in futs.items():
                out[i] = fut.result()  # a fault in a fit (not a worker's) is raised here, as in this process
        except (BrokenProcessPool, OSError) as exc:  # no processes, or a worker that died (BrokenProcessPool)
            if pool is not None:
                _drop_pool(pool)
            if warn is not None:
                warn(f"the candidates were measured one after the other: the measurement workers could not run ({type(exc).__name__}: {exc})")
    for i, c in enumerate(codes):
        if out[i] is None:
            out[i] = _candidate_task(views, c, probs.get(c, 0.0), cfg, rotational)
    docs, fits = [], []
    for c, (status, value) in zip(codes, out):
        if status == "ok":
            docs.append(value[0])
            fits.append(value[1])
        else:
            docs.append(None)
            fits.append({"archetype": c, "p": probs.get(c, 0.0), "error": value})
    return docs, fits


def measure_candidates_pruned(views: dict[str, View], codes: list[str], probs: dict[str, float], cfg: MeasureConfig,
                              rotational: bool | None = None, warn=None, measure_batch=None) -> tuple[list, list]:
    """`measure_candidates` that leaves out the candidates that cannot be chosen whatever their
    fit. The classifier's first candidates are measured first (``cfg.workers`` at a time); then
    a candidate is measured only while the highest score it could reach with a perfect fit
    (`pipeline.measure.choice.ChoiceModel.upper_bound`) is at least the best score among the
    candidates measured so far that fit within their ranges, or while it is a simpler archetype
    nested with the best one (Occam's rule could keep it). The choice is then the one measuring
    every candidate gives. A candidate left out gets an entry with ``skipped`` (its reason).
    Without the calibrated choice (or ``prune_candidates`` off) every candidate is measured.
    ``measure_batch(codes) -> (docs, entries)`` replaces `measure_candidates` (a replay of saved
    entries, say)."""
    from pipeline.measure.choice import load_choice

    if measure_batch is None:
        def measure_batch(batch: list[str]):
            return measure_candidates(views, batch, probs, cfg, rotational, warn)

    model = load_choice(cfg.choice_file) if cfg.choice == "calibrated" and cfg.prune_candidates else None
    if model is None or len(codes) < 2:
        return measure_batch(codes)

    def n_params(c: str) -> int:
        try:
            return len(_archetype(c).params)
        except Exception:  # noqa: BLE001 - an unknown code fails in its own measurement
            return 0

    docs: list = [None] * len(codes)
    fits: list = [None] * len(codes)
    pending = list(range(len(codes)))
    step = max(1, cfg.workers)
    batch = pending[:step]
    while batch:
        d, f = measure_batch([codes[i] for i in batch])
        for j, i in enumerate(batch):
            docs[i], fits[i] = d[j], f[j]
        pending = [i for i in pending if i not in batch]
        if not pending:
            break
        now = [f if f is not None else {"archetype": codes[i], "p": probs.get(codes[i], 0.0), "skipped": "not yet"}
               for i, f in enumerate(fits)]
        scores = candidate_scores(now, cfg)
        fitting = _fitting(now, scores, cfg) if cfg.range_rule else list(scores)
        if fitting:
            bar = max(scores[i] for i in fitting)
            best = candidate_order(now, cfg)[0]
            keep = []
            for i in pending:
                ub = model.upper_bound(probs.get(codes[i], 0.0), i == 0, n_params(codes[i]))
                if ub >= bar or (_nested(codes[i], codes[best]) and n_params(codes[i]) < n_params(codes[best])):
                    keep.append(i)
                else:
                    fits[i] = {"archetype": codes[i], "p": probs.get(codes[i], 0.0), "upper_bound": round(ub, 4),
                               "skipped": f"not measured: its best possible score {ub:.2f} is under the {bar:.2f} of a "
                                          "candidate that fits within its ranges"}
            pending = keep
        batch = pending[:step]
    return docs, fits


def _calibrated_review(doc: dict[str, Any], fits: list[dict[str, Any]], k: int, choice_p: float | None,
                       confidence: dict[str, Any] | None, reviewer: ReviewModel, cfg: MeasureConfig, st: Any) -> None:
    """Decide ``doc``'s review (the measurement of ``fits[k]``, the chosen candidate) by the
    calibrated model (`pipeline.measure.review`): the rules' reasons stay in the document as
    ``rule_notes`` and, where the product is not sent, warnings."""
    x = review_features(fits, k, choice_p, confidence, doc.get("measurements"))
    p = reviewer.probability(x)
    thr = cfg.review_p or reviewer.threshold
    notes = list(doc["review_reasons"])
    doc["rule_notes"] = notes
    doc["review_p"] = round(p, 4)
    st.results["review_p"] = round(p, 4)
    if p >= thr:
        doc["needs_review"] = True
        doc["review_reasons"] = [f"the model is likely wrong (calibrated probability {p:.2f}, review from {thr:.2f}): "
                                 + "; ".join(reviewer.reasons(x) or ["several small doubts together"])] + notes
    else:
        doc["needs_review"] = False
        doc["review_reasons"] = []
        doc["warnings"] += [f"{n} (not sent to review: calibrated probability of a wrong model {p:.2f}, under {thr:.2f})"
                            for n in notes]


def measure_views(job_dir: Path, code: str, config: MeasureConfig | None = None,
                  rotational: bool | None = None, candidates: list[dict[str, Any]] | None = None,
                  confidence: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run the measurement stage on ``job_dir/views`` for archetype ``code``; writes
    ``job_dir/measure/measurements.json`` and ``stage.json``. ``rotational`` None decides from
    the top view. ``candidates`` (the classifier's ``{"archetype", "p"}`` list) are measured
    too when ``verify_candidates`` is on, and the best fitting one is kept
    (`choose_candidate`); the comparison is in ``results["candidates"]``, and with ``review``
    'calibrated' the review is decided by the calibrated model over the choice, the fit and the
    classifier's ``confidence`` (its per-stage confidences). Returns the measurements document."""
    cfg = config or MeasureConfig()
    job_dir = Path(job_dir)
    views_dir = job_dir / "views"
    codes = [code]
    probs = {code: 1.0}
    if candidates and cfg.verify_candidates:
        for c in candidates:
            if c.get("archetype") and c["archetype"] not in codes:
                codes.append(c["archetype"])
        probs = {c["archetype"]: float(c.get("p", 0.0)) for c in candidates if c.get("archetype")}
        probs.setdefault(code, 1.0)
    with open_stage(job_dir, STAGE, inputs={"views": str(views_dir), "archetype": code, "rotational": rotational,
                                            "candidates": codes if len(codes) > 1 else None},
                    config=cfg) as st:
        views = load_views(views_dir)
        with st.timed("measure"):
            if len(codes) == 1:
                d, f = measure_candidate(views, code, probs.get(code, 0.0), cfg, rotational)
                docs, fits = [d], [f]
            else:
                docs, fits = measure_candidates_pruned(views, codes, probs, cfg, rotational, st.warn)
            if all(d is None for d in docs):
                raise MeasureError("none of the candidate archetypes could be measured: "
                                   + "; ".join(f"{f['archetype']}: {f.get('error') or f.get('skipped')}" for f in fits))
            order = candidate_order(fits, cfg)
            k = order[0] if order else 0
            doc = docs[k]
        if len(codes) > 1:
            st.results["candidates"] = fits
            st.results["chosen"] = fits[k]["archetype"]
            pk = choice_probability(fits, k, cfg)
            if pk is not None:
                st.results["choice_p"] = round(pk, 4)
            reviewer = load_review(cfg.review_file) if cfg.review == "calibrated" else None
            if cfg.review == "calibrated" and reviewer is None:
                raise MeasureError(f"the calibrated review's model {cfg.review_file or REVIEW_PATH} is missing "
                                   "(set review = 'rules' to review by the rules alone)")
            if reviewer is not None:
                _calibrated_review(doc, fits, k, pk, confidence, reviewer, cfg, st)
            elif pk is not None and pk < cfg.review_choice_p:
                doc["needs_review"] = True
                doc["review_reasons"].append(
                    f"the choice of {fits[k]['archetype']} among the candidates is unsure (calibrated probability "
                    f"{pk:.2f}, expected at least {cfg.review_choice_p:g})")
            if k != 0:
                why = choice_reason(fits, k, cfg)
                st.results["choice_reason"] = why
                st.warn(f"archetype {fits[k]['archetype']} was kept instead of the classifier's {code}: {why}")
            code = fits[k]["archetype"]
            worst = max(float(fits[k].get("profile_rms_mm") or 0.0), float(fits[k].get("top_rms_mm") or 0.0))
            if cfg.no_fit_mm and worst > cfg.no_fit_mm:
                why = (f"no archetype of the catalog fits the product: the best, {code}, misses its silhouettes by "
                       f"{worst:.1f} mm RMS (at most {cfg.no_fit_mm:g} mm for a catalogable product)")
                doc.update(catalogable=False, not_catalogable=why, needs_review=True)
                doc["review_reasons"].insert(0, why)
        doc.pop("_profiles", None)
        write_json(st.dir / "measurements.json", doc)
        st.outputs["measurements"] = "measurements.json"
        if len(codes) > 1:
            # the other measured candidates, best first: the model stage's fallbacks when the
            # chosen one cannot be built
            others = [docs[i] for i in order[1:] if docs[i] is not None]
            for d in others:
                d.pop("_profiles", None)
            write_json(st.dir / "candidates.json", others)
            st.outputs["candidates"] = "candidates.json"
        st.results.update({"archetype": code, "rotational": doc["rotational"], "parameters": doc["parameters"],
                           "needs_review": doc["needs_review"], "rms_mm": doc["refinement"]["rms_mm"]})
        if doc.get("catalogable") is False:
            st.results.update(catalogable=False, archetype=None, closest_archetype=code,
                              not_catalogable=doc["not_catalogable"])
        for r in doc["review_reasons"]:
            st.warn(r)
        for w in doc["warnings"]:
            st.warn(w)
    return doc
