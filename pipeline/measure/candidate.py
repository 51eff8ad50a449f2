"""One candidate archetype measured on the views: `measure` (the derivative analysis's first
values, the least-squares refinement and its fallbacks, the section shapes from the top outline
or the diagonal view, the range checks, the revolve profile) and `measure_candidate` (its entry
for the candidate choice: the profile and top outline residuals, the parameters out of range,
whether its defining features show)."""
from __future__ import annotations

import time
from typing import Any

import cv2
import numpy as np

import catalog
from catalog.params import visibility_scale
from pipeline.measure.config import MeasureConfig
from pipeline.measure.errors import UnmeasurableError
from pipeline.measure.derivative import Initial
from pipeline.measure.families import measure_initial, recipe_of, step_px
from pipeline.measure.fit import LOSS_SCALE_MM, _rows, profile_residual, refine, refine_diagonal, refine_top
from pipeline.measure.retries import refit
from pipeline.measure.ranges import check_ranges
from pipeline.measure.rims import recessed_lid, top_rim
from pipeline.measure.roof import flat_topped, profile_below, roof_start
from pipeline.measure.silhouette import Profile, View, product_blob, top_radial, vertical_profile
from pipeline.measure.choice import out_of_range
from pipeline.measure.outlines import make_shape, polygon_radial, ring_polygons

#: Directions along which the top outline's radius is read (180 rays).
TOP_ANGLES = np.linspace(0, 2 * np.pi, 180, endpoint=False)
#: XY direction across which the diagonal ``front_right`` view measures half-sizes.
DIAGONAL = np.array([np.sqrt(0.5), np.sqrt(0.5)])

#: A round top's front and side profiles differ by at most this much (median, mm)...
ROUND_AGREE_MM = 0.3
#: ...compared on their rows this far (mm) from the base and the top edge.
ROUND_EDGE_MM = 1.0
#: The front and the right view of one product are as tall to within this much, mm.
VIEWS_HEIGHT_TOLERANCE_MM = 2.0
#: A narrowing over a flat top lower than this (mm) is not cut as a hull's roof.
ROOF_MIN_MM = 0.5
#: Silhouettes whose centre lines are farther than this (mm) off the Z axis get a warning.
OFF_AXIS_MM = 2.0
#: First value of a section's squareness exponent in its fit (2: an ellipse; higher: squarer).
SQUARENESS_START = 3.0
#: A rotational product's squareness: its sections are circles.
CIRCLE_SQUARENESS = 2.0
#: Rays packed over each rounded corner of the top outline for its corner radius.
CORNER_RAYS = 60


def get_archetype(code: str):
    """The catalog's archetype ``code``; an unknown code is an `UnmeasurableError`."""
    try:
        return catalog.get(code)
    except catalog.UnknownArchetype as exc:
        raise UnmeasurableError(str(exc)) from exc


def is_round(top: View, F: Profile, S: Profile, cfg: MeasureConfig) -> tuple[bool, float]:
    """Whether the top outline is a circle and the front and side profiles agree."""
    r = top_radial(top, TOP_ANGLES)
    spread = float(np.std(r) / max(np.mean(r), 1e-9))
    zq = F.z[(F.z > F.z_bottom + ROUND_EDGE_MM) & (F.z < F.z_top - ROUND_EDGE_MM)]
    agree = float(np.median(np.abs(F.at(zq) - S.at(zq)))) if zq.size else np.inf
    return spread < cfg.round_circle_tolerance and agree < ROUND_AGREE_MM, spread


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


def _one_blas_thread():
    """Small dense least-squares problems run hundreds of times faster on one BLAS thread
    than on a machine whose cores are busy."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(1, user_api="blas")


def measure(views: dict[str, View], code: str, config: MeasureConfig | None = None,
            rotational: bool | None = None) -> dict[str, Any]:
    """Measure archetype ``code`` on loaded views (front, right, top). Returns the
    measurements document (see the module docstring)."""
    with _one_blas_thread():
        doc = _measure(views, code, config, rotational)
        if recipe_of(get_archetype(code)).low_lid and doc.get("roof_cut_mm") \
                and any(not m["in_range"] for m in doc["measurements"]):
            # what looked like a hull's roof over the flat top may be the product's own low lid (a
            # tapered lid rising to a ridge): measured without the cut, it is kept where it fits
            # within the ranges
            alt = _measure(views, code, config, rotational, roof_cut=False)
            if all(m["in_range"] for m in alt["measurements"]):
                alt["warnings"].append(f"a {doc['roof_cut_mm']:.1f} mm narrowing over the top measured as the "
                                       f"product's own (cut as a hull's roof, archetype {code} was out of its ranges)")
                doc = alt
        return doc


def _profiles(views: dict[str, View], code: str, cfg: MeasureConfig):
    """(front, side, diagonal or None, blobs): the views' half-profiles with the base on z = 0."""
    for name in ("front", "right"):
        if name not in views:
            raise UnmeasurableError(f"archetype {code} is measured on the front and right views; the '{name}' view is missing")
    blobs = {name: product_blob(v) for name, v in views.items()}
    F = vertical_profile(views["front"], cfg.median_px, blobs["front"])
    S = vertical_profile(views["right"], cfg.median_px, blobs["right"])
    if abs(F.height - S.height) > VIEWS_HEIGHT_TOLERANCE_MM:
        raise UnmeasurableError(f"the front view is {F.height:.1f} mm tall and the right view {S.height:.1f} mm: "
                                "expected the same product in both (views disagree)")
    D = vertical_profile(views["front_right"], cfg.median_px, blobs["front_right"]) if "front_right" in views else None
    # measure in the model's frame: base on z = 0
    zb = F.z_bottom
    for P in (F, S) if D is None else (F, S, D):
        P.z = P.z - zb
        P.z_top, P.z_bottom = P.z_top - zb, P.z_bottom - zb
    return F, S, D, blobs


def _cut_roof(arch, F: Profile, S: Profile, roof_cut: bool, warnings: list[str]):
    """(front, side, roof mm): a flat-topped archetype's profiles cut under a hull's roof."""
    if not (flat_topped(arch) and roof_cut):
        return F, S, 0.0
    zr = max(roof_start(F), roof_start(S))
    if zr >= F.z_top - ROOF_MIN_MM:
        return F, S, 0.0
    roof_mm = F.z_top - zr
    warnings.append(f"a {F.z_top - zr:.1f} mm roof stands over the flat top (the reconstruction's, where no "
                    f"camera looks along the top): the top is measured at its rim, {zr:.1f} mm")
    return profile_below(F, zr), profile_below(S, zr), roof_mm


def _residual_cost(arch, F: Profile, S: Profile, rotational: bool):
    """The refinement's robust objective over the front/side profiles, for a parameter set."""
    fr, sr = _rows(F), _rows(S)

    def cost(p):
        q = arch.circular(p) if rotational else p
        try:
            r = profile_residual(arch, q, F, S, rotational, fr, sr)
        except Exception:
            return np.inf
        return float(np.sum(np.sqrt(1 + (r / LOSS_SCALE_MM) ** 2) - 1))

    return cost


def _fit_top(arch, params, top_names, views, D, blobs, rotational, ini, reasons):
    """The top-view parameters (a section's squareness, a rounded corner's radius) fitted to the
    diagonal view or the top outline: (params, their fits)."""
    top = views.get("top")
    top_fit = {}
    for name in top_names:
        if rotational:
            params[name] = CIRCLE_SQUARENESS if name == "squareness" else params[name]
            continue
        if name == "squareness" and D is not None:
            # the diagonal view sees every section's shape; the top outline only the widest
            x0 = SQUARENESS_START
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
            x0 = SQUARENESS_START
        else:  # a rounded corner: rays packed over the four corners, where the radius shows
            a, b = params["width"] / 2, params["depth"] / 2
            rmax = min(a, b)
            x0 = corner_radius_initial(top, blobs["top"], a, b)
            q = np.linspace(np.arctan2(b - rmax, a), np.arctan2(b, a - rmax), CORNER_RAYS)
            angles = np.concatenate([q, np.pi - q, np.pi + q, -q])
        r = top_radial(top, angles, blobs["top"])
        v, rms, u = refine_top(arch, params, name, r, angles, x0)
        params[name] = v
        top_fit[name] = {"rms_mm": rms, "uncertainty": u}
        ini.set(name, x0, "top", "section shape fitted to the top outline radius (180 rays)")
    return params, top_fit


def _records(arch, params, ini, start, fit, top_fit, rotational, cfg, reasons) -> list[dict[str, Any]]:
    """One record per parameter: value, where it was read, first value, uncertainty, range."""
    bad = check_ranges(arch, params)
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
    return records


def _rotational(arch, code, views, F, S, cfg, rotational):
    """(rotational, the top outline's spread): asked for, or read from a round top."""
    top = views.get("top")
    round_, spread = False, None
    if top is not None and arch.can_rotate:
        round_, spread = is_round(top, F, S, cfg)
    if rotational is None:
        rotational = bool(round_)
    elif rotational and not arch.can_rotate:
        raise UnmeasurableError(f"archetype {code} ({arch.name}) has no rotational development")
    return rotational, spread


def _measure(views: dict[str, View], code: str, config: MeasureConfig | None,
             rotational: bool | None, roof_cut: bool = True) -> dict[str, Any]:
    cfg = config or MeasureConfig()
    arch = get_archetype(code)
    recipe_of(arch)
    t0 = time.perf_counter()
    F, S, D, blobs = _profiles(views, code, cfg)
    reasons: list[str] = []
    warnings: list[str] = []
    F, S, roof_mm = _cut_roof(arch, F, S, roof_cut, warnings)
    rotational, spread = _rotational(arch, code, views, F, S, cfg, rotational)
    off = float(np.median(F.centre)), float(np.median(S.centre))
    if max(abs(off[0]), abs(off[1])) > OFF_AXIS_MM:
        warnings.append(f"the silhouettes are off the Z axis by ({off[0]:.2f}, {off[1]:.2f}) mm: the product is not symmetric about its axis")

    t1 = time.perf_counter()
    cost = _residual_cost(arch, F, S, rotational)
    ini: Initial = measure_initial(arch, F, S, cost)
    start = arch.defaults()
    start.update(ini.values)
    if rotational:
        start = arch.circular(start)
    top_names = [p.name for p in arch.params if p.view.value == "top"]
    free = [p.name for p in arch.params if p.name not in top_names
            and not (rotational and p.name.startswith("depth_"))]
    fit = refine(arch, start, free, F, S, rotational, cfg.max_nfev)
    fit = refit(arch, fit, free, F, S, rotational, cfg, cost, ini, warnings)
    params, top_fit = _fit_top(arch, dict(fit.params), top_names, views, D, blobs, rotational, ini, reasons)
    if rotational:
        params = arch.circular(params)
    t2 = time.perf_counter()

    records = _records(arch, params, ini, start, fit, top_fit, rotational, cfg, reasons)
    if fit.rms_mm > cfg.max_rms_mm:
        reasons.append(f"archetype {code} does not fit the silhouettes: residual {fit.rms_mm:.2f} mm RMS "
                       f"(expected under {cfg.max_rms_mm:g} mm)")
    doc = {
        "archetype": code, "name": arch.name, "family": arch.family, "rotational": bool(rotational),
        "top_outline_spread": spread, "units": "mm", "mm_per_px": F.mm_per_px, "step_px": step_px(arch),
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
        _revolved(doc, arch, F, S, cfg)
    doc["_profiles"] = (F, S)
    return doc


def _revolved(doc: dict[str, Any], arch, F: Profile, S: Profile, cfg: MeasureConfig) -> None:
    """A rotational product's revolve profile, with a recessed lid inside a rim where its recipe
    models one."""
    prof = revolve_profile(F, S, cfg.profile_tolerance_mm, cfg.profile_max_points)
    rim = top_rim(F, S, cfg) if cfg.recessed_lid else None
    if rim is not None and arch.recipe.rim:
        prof = recessed_lid(prof, rim)
        doc["rim"] = {k: round(v, 3) for k, v in rim.items()}
        doc["warnings"].append(f"a rim stands {rim['crest_radius_mm'] - rim['wall_radius_mm']:.2f} mm proud round the top: "
                               f"the lid is modeled recessed {rim['depth_mm']:.1f} mm inside it (the views cannot see into the rim)")
    doc["profile"] = prof.round(4).tolist()


def top_outline_rms(views: dict[str, View], code: str, doc: dict[str, Any]) -> float | None:
    """RMS difference (mm) between the top view's outline radius and that of the model measured
    as ``code`` (``doc``), along `TOP_ANGLES`; None without a top view or model outline."""
    top = views.get("top")
    if top is None:
        return None
    try:
        measured = top_radial(top, TOP_ANGLES)
        if doc.get("profile"):  # revolved: a circle of the profile's largest radius
            model = np.full(len(TOP_ANGLES), max(r for r, _ in doc["profile"]))
        else:
            polys = ring_polygons(make_shape(get_archetype(code), doc["parameters"], bool(doc.get("rotational"))))
            if not polys:
                return None
            model = polygon_radial(polys, TOP_ANGLES)
    except Exception:  # an outline that cannot be compared does not decide
        return None
    ok = np.isfinite(measured) & np.isfinite(model)
    return float(np.sqrt(np.mean((model[ok] - measured[ok]) ** 2))) if ok.any() else None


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
    return out_of_range(code, params)


def shows_features(code: str, params: dict[str, float], scale: float = 1.0) -> bool | None:
    """Whether measured parameters show the features that tell archetype ``code`` from its catalog
    neighbours (its sampling predicate: a bulge, a dome, a taper of at least max(3 mm, 2%), that
    size times ``scale``); None for an archetype without one or parameters it cannot judge."""
    acc = get_archetype(code).schema.accept
    if acc is None:
        return None
    try:
        with visibility_scale(scale):
            return bool(acc.fn(params))
    except Exception:  # parameters outside what the predicate can read
        return None
