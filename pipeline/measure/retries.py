"""The refinement's second tries, where the first fit of a candidate archetype is poor: the body's
profile stations started again from other placements, a bottle's apical height placed together
with its stations, and thin bands a visual hull hides held at their ranges' ends. Which apply is
the archetype's recipe (``stations``, ``apical``, ``held_bands``)."""
from __future__ import annotations

import itertools

import numpy as np

from catalog.families._common import top_total
from pipeline.measure.derivative import combined_changes
from pipeline.measure.fit import refine
from pipeline.measure.stations import smooth_station_search, top_half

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
#: Heights of a bottle's apical part tried with the stations: APICAL_GRID from APICAL_MIN_MM up to
#: APICAL_MAX_SHARE of the product's height (and at least half a millimetre more)...
APICAL_MIN_MM = 4.0
APICAL_MAX_SHARE = 0.35
APICAL_GRID = 12
#: ...each with the stations searched on a grid of this many heights (`smooth_station_search`).
APICAL_STATION_GRID = 12
#: The heights of the parts above a bottle's body, taken off its height to give the body's top.
APICAL_PARTS = ("dome_height", "shoulder_height", "neck_height", "cap_height", "cone_height")
#: A held band's fit is kept where it adds at most this share of the free fit's residual...
SEAL_HOLD_TOLERANCE = 0.1
#: ...and this many mm.
SEAL_HOLD_MARGIN_MM = 0.05


def station_names(free: list[str]) -> list[str]:
    """The free station heights ``z_k``, base to top."""
    return sorted((k for k in free if k.startswith("z_")), key=lambda k: int(k[2:]))


def refit(arch, fit, free, F, S, rotational, cfg, cost, ini, warnings):
    """The first fit ``fit`` of ``arch``, improved by the second tries its recipe allows."""
    rec = arch.recipe
    zn = station_names(free)
    if fit.rms_mm > RETRY_RMS_MM and (rec.stations == "smooth" or zn):
        fit = restart_stations(arch, fit, free, zn, F, S, rotational, cfg, cost, ini)
    if RETRY_RMS_MM < fit.rms_mm < APICAL_RETRY_MAX_RMS_MM and rec.stations is not None and zn:
        # (up to a fit 4 mm RMS off: a real product's hull, the YCB mustard bottle's say, can leave
        # the first fit with its shoulder twice too tall and every station below it misplaced)
        fit = apical_and_stations(arch, fit, free, F, S, rotational, cfg, cost, ini)
    if rec.held_bands:
        fit = held_bands(arch, fit, free, F, S, rotational, cfg, warnings)
    return fit


def _with_stations(F, S, params, zn, zs) -> dict:
    """``params`` with the stations ``zn`` at heights ``zs`` and the profiles' sizes read there."""
    out = dict(params)
    for k, z in zip(zn, zs):
        out[k] = float(z)
        out[f"width_{k[2:]}"] = 2 * float(F.at(z))
        out[f"depth_{k[2:]}"] = 2 * float(S.at(z))
    return out


def _station_starts(arch, fit, zn, F, S, cost) -> tuple[float, list[tuple[str, list[float]]]]:
    """(the body's top, the named placements of the stations to start again from)."""
    rec = arch.recipe
    bt = fit.params["height"] - sum(fit.params.get(k, 0.0) for k in APICAL_PARTS)
    starts = [("evenly spread stations", list(np.linspace(0, bt, len(zn) + 2)[1:-1]))]
    ch = combined_changes(F, S, rec.step_px, STATION_MARGIN_MM, bt - STATION_MARGIN_MM, thresh=STATION_SLOPE_CHANGE)
    ch = sorted(z for z, _ in sorted(ch, key=lambda t: -t[1])[: len(zn)])
    if len(ch) == len(zn):
        starts.append(("strongest slope changes", ch))
    # and from the best of a coarse grid of station heights (sizes read there); a smooth body's
    # stations are searched on the profiles instead (below)
    best, best_c = None, np.inf
    for combo in ([] if rec.stations == "smooth" else itertools.combinations(
            np.linspace(STATION_MARGIN_MM, bt - STATION_MARGIN_MM, STATION_GRID), len(zn))):
        c = cost(_with_stations(F, S, fit.params, zn, combo))
        if c < best_c:
            best, best_c = list(combo), c
    if best is not None:
        starts.append(("the best of a coarse grid of stations", best))
    if rec.stations is not None:
        # the body is a PCHIP (smooth) or straight walls (linear) through its stations: search the
        # station heights on the profiles themselves (no model built, every set of a grid and then
        # each station on finer steps), then refine from there
        zs_, _ = smooth_station_search(F, S, bt, len(zn), linear=rec.stations == "linear")
        if len(zs_) == len(zn):
            starts.append(("the station heights that best interpolate the profiles", zs_))
    return bt, starts


def restart_stations(arch, fit, free, zn, F, S, rotational, cfg, cost, ini):
    """Stations of a smooth loft are weak features: the fit started again from stations spread
    evenly, from the strongest slope changes of the profiles, from the best of a coarse grid and
    from the heights that best interpolate the profiles; the best `REFINE_STARTS` refined, and
    the best of all kept."""
    if not zn:
        return fit
    bt, starts = _station_starts(arch, fit, zn, F, S, cost)
    alts = []
    for how, zs in starts:
        alt = _with_stations(F, S, fit.params, zn, zs)
        if rotational:
            alt = arch.circular(alt)
        alts.append((cost(alt), how, alt))
        if how.startswith("the station heights"):
            # and the end profiles read on the silhouettes too (the first fit may have left them
            # far off with the stations)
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
    return fit


def _apical_trial(arch, params, name, c, rest, zn, F, S, rotational):
    """``params`` with the apical part ``name`` ``c`` mm tall and the stations searched on the
    profiles below it; None where the search places too few."""
    H = params["height"]
    p = dict(params)
    p[name] = float(c)
    bt = H - rest - c
    zs, _ = smooth_station_search(F, S, bt, len(zn), n_grid=APICAL_STATION_GRID, linear=arch.recipe.stations == "linear")
    if len(zs) != len(zn):
        return None
    for k, z in zip(zn, zs):
        p[k] = float(z)
    for j, z in [(int(k[2:]), z) for k, z in zip(zn, zs)] + [(0, END_PROFILE_MM)]:
        p[f"width_{j}"] = 2 * float(F.at(min(z, H - END_PROFILE_MM)))
        p[f"depth_{j}"] = 2 * float(S.at(min(z, H - END_PROFILE_MM)))
    p[f"width_{len(zn) + 1}"], p[f"depth_{len(zn) + 1}"] = 2 * top_half(F, bt), 2 * top_half(S, bt)
    return arch.circular(p) if rotational else p


def apical_and_stations(arch, fit, free, F, S, rotational, cfg, cost, ini):
    """Last resort for a bottle that still fits poorly: the apical part's height and the
    body's stations placed together (the stations are searched on the profiles below each
    candidate height of the apical part), refined from the best; kept where it fits better.
    (A linear bottle's straight shoulder looks like one more profile: the first fit can spend a
    station on it and leave the body one short.)"""
    name = arch.recipe.apical
    if name is None:
        return fit
    zn = station_names(free)
    H = fit.params["height"]
    rest = top_total(arch.recipe.options["top"], fit.params) - fit.params[name]
    best, best_c = None, cost(fit.params)
    for c in np.linspace(APICAL_MIN_MM, max(APICAL_MIN_MM + 0.5, APICAL_MAX_SHARE * H), APICAL_GRID):
        p = _apical_trial(arch, fit.params, name, c, rest, zn, F, S, rotational)
        if p is None:
            continue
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


def held_bands(arch, fit, free, F, S, rotational, cfg, warnings):
    """A pouch's seal bands are the thinnest thing a station measures: on a visual hull the band
    above the filled body is lost in the tents the body's outline casts, so the fit can run its
    height down to nothing and its thickness past any film's. The recipe's ``held_bands`` fitted
    out of their catalog ranges are held at the ranges' nearest ends and the rest fitted again;
    kept where its residual stays within `SEAL_HOLD_TOLERANCE` and `SEAL_HOLD_MARGIN_MM` of the
    free fit's, with a warning."""
    schema = {p.name: p for p in arch.params}
    held = {k: min(max(fit.params[k], schema[k].min), schema[k].max) for k in arch.recipe.held_bands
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
