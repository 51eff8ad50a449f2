"""One candidate archetype measured on the views: `measure` (the derivative analysis's first
values, the least-squares refinement and its fallbacks, the section shapes from the top outline
or the diagonal view, the range checks, the revolve profile) and `measure_candidate` (its entry
for the candidate choice: the profile and top outline residuals, the parameters out of range,
whether its defining features show)."""
from __future__ import annotations

import itertools
import time
from typing import Any

import cv2
import numpy as np

from pipeline.measure.config import MeasureConfig
from pipeline.measure.errors import UnmeasurableError
from pipeline.measure.families import Initial, measure_initial
from pipeline.measure.fit import LOSS_SCALE_MM, _rows, profile_residual, refine, refine_diagonal, refine_top
from pipeline.measure.ranges import check_ranges
from pipeline.measure.rims import recessed_lid, top_rim
from pipeline.measure.roof import flat_topped, profile_below, roof_start
from pipeline.measure.silhouette import Profile, View, product_blob, top_radial, vertical_profile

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
#: A first fit worse than this (mm RMS) is refined again from other placements of its stations.
RETRY_RMS_MM = 0.08
#: The apical part's height and the stations are placed together for a bottle fitting up to this badly (mm RMS).
APICAL_RETRY_MAX_RMS_MM = 4.0
#: The stations' starts are kept this far (mm) above the base and under the body's top.
STATION_MARGIN_MM = 6.0
#: Least slope change of the profiles that places a station's start (`combined_changes`).
STATION_SLOPE_CHANGE = 0.01
#: Station heights of the coarse grid of starts, between the margins.
STATION_GRID = 14
#: Starts refined, the most promising first.
REFINE_STARTS = 2
#: The end profiles are read this far (mm) inside the base and the top edge.
END_PROFILE_MM = 0.3
#: First value of a section's squareness exponent in its fit (2: an ellipse; higher: squarer).
SQUARENESS_START = 3.0
#: A rotational product's squareness: its sections are circles.
CIRCLE_SQUARENESS = 2.0
#: Rays packed over each rounded corner of the top outline for its corner radius.
CORNER_RAYS = 60
#: Heights of a bottle's apical part tried with the stations: APICAL_GRID from APICAL_MIN_MM up to
#: APICAL_MAX_SHARE of the product's height (and at least half a millimetre more)...
APICAL_MIN_MM = 4.0
APICAL_MAX_SHARE = 0.35
APICAL_GRID = 12
#: ...each with the stations searched on a grid of this many heights (`smooth_station_search`).
APICAL_STATION_GRID = 12


def get_archetype(code: str):
    """The catalog's archetype ``code``; an unknown code is an `UnmeasurableError`."""
    import catalog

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
    arch = get_archetype(code)
    t0 = time.perf_counter()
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
    reasons: list[str] = []
    warnings: list[str] = []
    roof_mm = 0.0
    if flat_topped(arch) and roof_cut:
        zr = max(roof_start(F), roof_start(S))
        if zr < F.z_top - ROOF_MIN_MM:
            roof_mm = F.z_top - zr
            warnings.append(f"a {F.z_top - zr:.1f} mm roof stands over the flat top (the reconstruction's, where no "
                            f"camera looks along the top): the top is measured at its rim, {zr:.1f} mm")
            F, S = profile_below(F, zr), profile_below(S, zr)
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
    if max(abs(off[0]), abs(off[1])) > OFF_AXIS_MM:
        warnings.append(f"the silhouettes are off the Z axis by ({off[0]:.2f}, {off[1]:.2f}) mm: the product is not symmetric about its axis")

    t1 = time.perf_counter()
    fr, sr = _rows(F), _rows(S)

    def cost(p):
        q = arch.circular(p) if rotational else p
        try:
            r = profile_residual(arch, q, F, S, rotational, fr, sr)
        except Exception:
            return np.inf
        return float(np.sum(np.sqrt(1 + (r / LOSS_SCALE_MM) ** 2) - 1))

    ini: Initial = measure_initial(arch, F, S, cost)
    start = arch.defaults()
    start.update(ini.values)
    if rotational:
        start = arch.circular(start)
    top_names = [p.name for p in arch.params if p.view.value == "top"]
    free = [p.name for p in arch.params if p.name not in top_names
            and not (rotational and p.name.startswith("depth_"))]
    fit = refine(arch, start, free, F, S, rotational, cfg.max_nfev)
    if fit.rms_mm > RETRY_RMS_MM and (arch.family == "05" or any(k.startswith("z_") for k in free)):
        # stations of a smooth loft are weak features: also start from stations spread evenly
        # and from the strongest slope changes of the profiles
        from pipeline.measure.families import combined_changes, smooth_station_search, step_px, top_half

        zn = sorted((k for k in free if k.startswith("z_")), key=lambda k: int(k[2:]))
        if zn:
            bt = fit.params["height"] - sum(fit.params.get(k, 0.0) for k in ("dome_height", "shoulder_height", "neck_height", "cap_height", "cone_height"))
            starts = [("evenly spread stations", list(np.linspace(0, bt, len(zn) + 2)[1:-1]))]
            ch = combined_changes(F, S, step_px(code), STATION_MARGIN_MM, bt - STATION_MARGIN_MM,
                                  thresh=STATION_SLOPE_CHANGE)
            ch = sorted(z for z, _ in sorted(ch, key=lambda t: -t[1])[: len(zn)])
            if len(ch) == len(zn):
                starts.append(("strongest slope changes", ch))
            # and from the best of a coarse grid of station heights (sizes read there); a
            # smooth body's stations are searched on the profiles instead (below)
            best, best_c = None, np.inf
            for combo in ([] if arch.family == "05" else itertools.combinations(
                    np.linspace(STATION_MARGIN_MM, bt - STATION_MARGIN_MM, STATION_GRID), len(zn))):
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
                    alt["width_0"], alt["depth_0"] = 2 * float(F.at(END_PROFILE_MM)), 2 * float(S.at(END_PROFILE_MM))
                    alt[f"width_{last}"], alt[f"depth_{last}"] = 2 * top_half(F, bt), 2 * top_half(S, bt)
                    if rotational:
                        alt = arch.circular(alt)
                    alts.append((cost(alt), how + " (end profiles read there)", alt))
            alts.sort(key=lambda t: t[0])
            for _, how, alt in alts[:REFINE_STARTS]:  # refine from the most promising starts
                fit2 = refine(arch, alt, free, F, S, rotational, cfg.max_nfev)
                if fit2.rms_mm < fit.rms_mm:
                    fit = fit2
                    for k in zn:
                        ini.trace[k]["feature"] = ini.trace[k]["feature"].split("; refined from")[0] + f"; refined from {how}"
    if RETRY_RMS_MM < fit.rms_mm < APICAL_RETRY_MAX_RMS_MM and arch.family in ("04", "05") and any(k.startswith("z_") for k in free):
        # (up to a fit 4 mm RMS off: a real product's hull, the YCB mustard bottle's say, can leave
        # the first fit with its shoulder twice too tall and every station below it misplaced)
        fit = _apical_and_stations(arch, fit, free, F, S, rotational, cfg, cost, ini)
    if arch.family == "01":
        fit = _held_seals(arch, fit, free, F, S, rotational, cfg, warnings)
    params = dict(fit.params)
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
    if rotational:
        params = arch.circular(params)
    t2 = time.perf_counter()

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
    for c in np.linspace(APICAL_MIN_MM, max(APICAL_MIN_MM + 0.5, APICAL_MAX_SHARE * H), APICAL_GRID):
        p = dict(fit.params)
        p[name] = float(c)
        bt = H - rest - c
        zs, _ = smooth_station_search(F, S, bt, len(zn), n_grid=APICAL_STATION_GRID, linear=linear)
        if len(zs) != len(zn):
            continue
        for k, z in zip(zn, zs):
            p[k] = float(z)
        for j, z in [(int(k[2:]), z) for k, z in zip(zn, zs)] + [(0, END_PROFILE_MM)]:
            p[f"width_{j}"] = 2 * float(F.at(min(z, H - END_PROFILE_MM)))
            p[f"depth_{j}"] = 2 * float(S.at(min(z, H - END_PROFILE_MM)))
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
    from pipeline.measure.choice import out_of_range

    return out_of_range(code, params)


def shows_features(code: str, params: dict[str, float], scale: float = 1.0) -> bool | None:
    """Whether measured parameters show the features that tell archetype ``code`` from its catalog
    neighbours (its sampling predicate: a bulge, a dome, a taper of at least max(3 mm, 2%), that
    size times ``scale``); None for an archetype without one or parameters it cannot judge."""
    from catalog.params import visibility_scale

    acc = get_archetype(code).schema.accept
    if acc is None:
        return None
    try:
        with visibility_scale(scale):
            return bool(acc.fn(params))
    except Exception:  # parameters outside what the predicate can read
        return None
