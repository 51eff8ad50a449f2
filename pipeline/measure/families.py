"""First measurement of each archetype's parameters from its half-profiles (paper, section 3.4).

The derivative analysis (`pipeline.measure.derivative`) walks up the half-front profile from the
base and looks for slope changes, the slope taken over the archetype's step of pixels (its
recipe's ``step_px``): they place the archetype's reference geometries (profiles, seal bands, cap
and neck, lid) in Z. Each primitive's X size is then read on the front profile and its Y size on
the side profile at the same Z. Every value is traced to its view and feature; the least-squares
refinement (`pipeline.measure.fit`) starts from these values.

Each archetype names its reader in its catalog recipe (`catalog.recipe.MeasureRecipe`); `READERS`
holds them. A new archetype that reads like an existing one needs nothing here.
"""
from __future__ import annotations

import numpy as np

from catalog.families._common import top_total
from catalog.families.bottles import MIN_GAP
from pipeline.measure.derivative import (Initial, combined_changes, end_value, slope_changes, slopes, walk_down_until,
                                         walk_up_until)
from pipeline.measure.errors import UnmeasurableError
from pipeline.measure.silhouette import Profile
from pipeline.measure.stations import extrema_stations

#: Highest apical part tried, as a share of the product's height, per apical height parameter.
APICAL_SHARE = {"dome_height": 0.35, "cone_height": 0.35, "shoulder_height": 0.22}


def recipe_of(arch):
    """The archetype's measure recipe; an archetype that declares none is an `UnmeasurableError`."""
    if arch.recipe is None:
        raise UnmeasurableError(f"archetype {arch.code} ({arch.name}) declares no measure recipe in the catalog: "
                                "expected one naming its reader (catalog.recipe.MeasureRecipe)")
    return arch.recipe


def step_px(arch) -> int:
    """The archetype's slope step of the derivative analysis, pixels."""
    return int(recipe_of(arch).step_px)


def measure_initial(arch, F: Profile, S: Profile, cost=None) -> Initial:
    """First values of every front/side parameter of archetype `arch`, by the reader its recipe
    names. ``cost(values)`` (the refinement's objective) picks among candidate heights of a weak
    feature (a bottle's apical part, a lid's foot, a tube's crimp)."""
    reader = READERS[recipe_of(arch).reader]
    ini = Initial()
    H = F.height
    ini.set("height", H, "front", "top edge of the silhouette above its base")
    reader(arch, F, S, H, step_px(arch), ini, cost)
    return ini


def _grid(arch, ini, cost, name, cands) -> None:
    """Replace ini's `name` with the candidate of least refinement cost (the others held)."""
    base = arch.defaults()
    base.update(ini.values)
    best, best_c = base[name], cost(base)
    for c in cands:
        p = dict(base)
        p[name] = float(c)
        v = cost(p)
        if v < best_c:
            best, best_c = float(c), v
    if best != base[name]:
        ini.values[name] = best
        ini.trace[name]["feature"] += "; chosen by the silhouette residual among candidates"


def _envelope(arch, F, S, H, step, ini, cost=None):
    """A pouch: the film body's width and depth, and the top seal band walked down from the top
    (a flat pouch's bottom band too; a stand-up pouch stands on its gusset)."""
    standup = bool(arch.recipe.options.get("standup"))
    ini.set("width", 2 * F.mean_over(0.1 * H, 0.9 * H), "front", "median half-width of the film body x 2")
    bmax = float(S.half.max())
    ini.set("depth", 2 * bmax, "right", "widest half-depth x 2", float(S.z[np.argmax(S.half)]))
    ts = S.mean_over(H - 1.5, H - 0.4)
    ini.set("seal_thickness", 2 * ts, "right", "half-depth of the top seal band x 2", H - 1.0)
    thr = ts + max(0.15, 0.05 * (bmax - ts))
    z = walk_down_until(S, H - 0.4, lambda h: h > thr)
    sh = H - z if z is not None else 0.05 * H
    ini.set("seal_height", max(sh, 1.0), "right", "walking down from the top: where the body leaves the seal band", z)
    if not standup:
        zb = walk_up_until(S, 0.4, lambda h: h > thr)
        if zb is not None:
            ini.values["seal_height"] = 0.5 * (ini.values["seal_height"] + zb)
            ini.trace["seal_height"]["feature"] += "; mean with the bottom band"


def _walls(F, S, H, ini) -> None:
    """A box's width and depth: the median half-sizes of its walls x 2."""
    ini.set("width", 2 * F.mean_over(0.05 * H, 0.95 * H), "front", "median half-width of the walls x 2")
    ini.set("depth", 2 * S.mean_over(0.05 * H, 0.95 * H), "right", "median half-depth of the walls x 2")


def _box(arch, F, S, H, step, ini, cost=None):
    """A box: its walls; a rounded box's corner radius starts at the recipe's value and is fitted
    to the top outline."""
    _walls(F, S, H, ini)
    r0 = arch.recipe.options.get("corner_radius_start_mm")
    if r0 is not None:
        ini.set("corner_radius", r0, "top", "rounded corner of the top outline (fitted)")


def _bulged_box(arch, F, S, H, step, ini, cost=None):
    """A box whose faces bow out most at mid-height: the corners show at the base and the top rows."""
    _walls(F, S, H, ini)
    for size, bulge, P, view in (("width", "bulge_side", F, "front"), ("depth", "bulge_front", S, "right")):
        ends = 0.5 * (P.mean_over(0.3, 1.5) + P.mean_over(H - 1.5, H - 0.3))
        ini.set(size, 2 * ends, view, "half-size at the base and top rows (the edges) x 2")
        mid = P.mean_over(0.45 * H, 0.55 * H)
        ini.set(bulge, max(mid - ends, 0.0), view, "half-size at mid-height minus at the edges", H / 2)


#: A lid's foot is searched among this many evenly spread heights besides the slope changes.
LID_GRID = 16


def _lid_values(tapered: bool, F: Profile, S: Profile, H: float, step: int, z_wall: float) -> dict[str, float]:
    """A lidded box's first values with the walls' top (the lid's foot) at ``z_wall``."""
    s = F.mm_per_px
    v = {"width": 2 * F.mean_over(0.05 * z_wall, 0.95 * z_wall), "depth": 2 * S.mean_over(0.05 * z_wall, 0.95 * z_wall),
         "lid_height": H - z_wall}
    if tapered:
        v["lid_top_width"] = 2 * end_value(F, z_wall + step * s, H - 1.0, H)
        v["lid_top_depth"] = 2 * end_value(S, z_wall + step * s, H - 1.0, H)
    return v


def _lidded_box(arch, F, S, H, step, ini, cost=None) -> None:
    """A box with a tapered or arched lid: the lid's foot is where the walls end. On a
    reconstruction the first slope change walking up can be the hull's bevel at the base, so
    (given the refinement's ``cost``) every slope change of the front profile and an even grid of
    heights are tried as the foot, each with the sizes read below it, and the one whose model fits
    the silhouettes best is kept."""
    tapered = arch.recipe.options.get("lid") == "tapered"
    what = "lid" if tapered else "arch"
    ch = slope_changes(F, step, 2.0, H - 2.0, thresh=0.1)
    first = ch[0][0] if ch else 0.8 * H
    how = f"first slope change walking up: the {what} starts"
    z_wall, vals = first, _lid_values(tapered, F, S, H, step, first)
    if cost is not None:
        lo = max(2.0, H - 120.0)
        feet = {round(z, 3) for z, _ in ch} | {round(float(z), 3) for z in np.linspace(lo, H - 3.0, LID_GRID)}
        base = arch.defaults()
        best_c = cost({**base, **ini.values, **vals})
        for z in sorted(feet):
            if not 2.0 <= z <= H - 3.0:
                continue
            v = _lid_values(tapered, F, S, H, step, z)
            c = cost({**base, **ini.values, **v})
            if c < best_c:
                z_wall, vals, best_c = z, v, c
        if z_wall != first:
            how = f"the {what}'s foot among the front profile's slope changes and {LID_GRID} heights, by the silhouette residual"
    ini.set("width", vals["width"], "front", "median half-width of the walls x 2")
    ini.set("depth", vals["depth"], "right", "median half-depth of the walls x 2")
    ini.set("lid_height", vals["lid_height"], "front", how, z_wall)
    if tapered:
        ini.set("lid_top_width", vals["lid_top_width"], "front", "taper line at the top edge x 2", H)
        ini.set("lid_top_depth", vals["lid_top_depth"], "right", "taper line at the top edge x 2", H)


def _tube(arch, F, S, H, step, ini, cost=None):
    """A tube standing on its cap: the cap, the cone up to the round body, the crimp band at the
    top; where the body eases into the crimp is a weak feature, chosen by ``cost`` among heights."""
    flip = bool(arch.recipe.options.get("flip"))
    s = F.mm_per_px
    rc = F.mean_over(0.3, 1.5)
    z_ch = walk_up_until(F, 0.5, lambda h: h < rc - max(0.4, 0.05 * rc))
    z_ch = z_ch - s / 2 if z_ch is not None else 0.08 * H
    ini.set("cap_height", z_ch, "front", "walking up from the base: the cap's edge drops to the nozzle", z_ch)
    if flip:
        ini.set("cap_width", 2 * rc, "front", "half-width of the cap x 2", 0.9)
        ini.set("cap_depth", 2 * S.mean_over(0.3, 1.5), "right", "half-depth of the cap x 2", 0.9)
    else:
        ini.set("cap_diameter", 2 * 0.5 * (rc + S.mean_over(0.3, 1.5)), "front", "half-size of the cap x 2 (front and side)", 0.9)
    # the side profile rises along the cone to the round body, then eases down into the crimp:
    # the body's diameter is its widest half-depth, reached where the cone ends
    above = S.z > z_ch + 0.5
    if not above.any():
        raise UnmeasurableError(f"{arch.code}: the side view shows nothing above the cap ({z_ch:.1f} mm): "
                                "no tube body to measure")
    R = float(S.half[above].max())
    z_body = walk_up_until(S, z_ch + 0.5, lambda h: h >= R - 0.12) or z_ch + 8.0
    ch = slope_changes(S, step, z_ch + 2 * step * s + 0.5, z_body + 3.0, thresh=0.1)
    if ch:
        z_body = ch[-1][0]
    ini.set("shoulder_height", z_body - z_ch, "right", "walking up from the cap: the cone reaches the widest half-depth", z_body)
    rn = end_value(F, z_ch + 0.4, min(z_ch + 0.4 + 0.6 * (z_body - z_ch), z_body - 0.2), z_ch)
    ini.set("nozzle_diameter", 2 * rn, "front", "cone line at the cap's top x 2", z_ch)
    ini.set("body_diameter", 2 * R, "right", "widest half-depth of the body x 2", z_body)
    cw = F.mean_over(H - 1.5, H - 0.4)
    ct = S.mean_over(H - 1.5, H - 0.4)
    ini.set("crimp_width", 2 * cw, "front", "half-width of the crimp band x 2", H - 1.0)
    ini.set("crimp_thickness", 2 * ct, "right", "half-depth of the crimp band x 2", H - 1.0)
    z = walk_down_until(S, H - 0.4, lambda h: h > ct + 0.3)
    L = (z if z is not None else 0.9 * H) - z_body
    # the body eases into the crimp with zero slope: the 0.3 mm rise is ~sqrt(0.1 / R) of the way
    z_crimp = (z if z is not None else 0.9 * H) + L * np.sqrt(0.1 / max(R - ct, 1.0))
    ini.set("crimp_height", max(H - z_crimp, 1.0), "right", "walking down from the top: where the body leaves the crimp", z_crimp)
    if cost is not None:
        _grid(arch, ini, cost, "crimp_height", np.linspace(3.0, min(20.0, 0.12 * H), 15))


def _bottle(arch, F, S, H, step, ini, cost=None):
    """A bottle: its apical part walked down from the top (neck and cap, dome or cone), then the
    body's profiles between the base and the apical part; the apical part's lower end is a weak
    feature, chosen by ``cost`` among heights."""
    rec = arch.recipe
    linear = rec.stations == "linear"
    n, top = int(rec.options["profiles"]), rec.options["top"]
    s = F.mm_per_px
    bt = H
    if top == "neck_cap":
        rc = F.mean_over(H - 1.2, H - 0.4)
        z = walk_down_until(F, H - 0.4, lambda h: h < rc - max(0.3, 0.04 * rc))
        z2 = z + s / 2 if z is not None else H - 0.1 * H
        ini.set("cap_diameter", 2 * rc, "front", "half-width of the cap x 2", H - 0.8)
        ini.set("cap_height", H - z2, "front", "walking down from the top: the cap's edge steps in to the neck", z2)
        rn = F.mean_over(z2 - 1.0, z2 - 0.3)
        ini.set("neck_diameter", 2 * rn, "front", "half-width of the neck x 2", z2 - 0.6)
        z = walk_down_until(F, z2 - 0.3, lambda h: h > rn + max(0.25, 0.03 * rn))
        z1 = z + s / 2 if z is not None else z2 - 5.0
        ini.set("neck_height", z2 - z1, "front", "walking down the neck: where the shoulder widens", z1)
        if linear:
            ch = slope_changes(F, step, 2.0, z1 - 1.5, thresh=0.06)
            bt = ch[-1][0] if ch else z1 - 20.0
            feat = "highest slope change under the neck: the cone shoulder meets the body"
        else:
            z_, sb, sa = slopes(F, step)
            sel = np.flatnonzero((z_ < z1 - 1.0) & (np.abs(sb) < 0.12))
            bt = float(z_[sel[-1]]) if sel.size else z1 - 20.0
            feat = "walking down the shoulder: where the wall turns vertical"
        ini.set("shoulder_height", z1 - bt, "front", feat, bt)
    elif top == "dome":
        z_, sb, sa = slopes(F, step)
        sel = np.flatnonzero((z_ < H - 2.0) & (np.abs(sb) < 0.12) & (np.abs(sa) < 0.25))
        bt = float(z_[sel[-1]]) if sel.size else 0.8 * H
        ini.set("dome_height", H - bt, "front", "walking down the dome: where the wall turns vertical", bt)
    elif top == "cone":
        tip = end_value(F, H - 2.0, H - 0.4, H)
        ini.set("tip_diameter", 2 * max(tip, 0.5), "front", "cone line at the top edge x 2", H)
        ch = slope_changes(F, step, 2.0, H - 3.0, thresh=0.06)
        bt = ch[-1][0] if ch else 0.75 * H
        ini.set("cone_height", H - bt, "front", "highest slope change: the body meets the cone", bt)
    _bottle_body(F, S, H, step, ini, n, linear, bt)
    grid = rec.apical
    if cost is not None and grid is not None:
        # the apical part's lower end is a weak feature: also try heights across its range
        base = arch.defaults()
        base.update(ini.values)
        rest = top_total(top, base) - base[grid]
        hi = APICAL_SHARE[grid] * H
        cands = [base[grid]] + list(np.linspace(4.0, max(4.5, min(hi, H - rest - 2 * MIN_GAP)), 14))
        best, best_c = base[grid], np.inf
        for c in cands:
            trial = Initial(dict(ini.values), dict(ini.trace))
            trial.values[grid] = float(c)
            _bottle_body(F, S, H, step, trial, n, linear, H - rest - c)
            p = dict(base)
            p.update(trial.values)
            v = cost(p)
            if v < best_c:
                best, best_c = float(c), v
        if best != base[grid]:
            ini.values[grid] = best
            ini.trace[grid]["feature"] += "; height chosen by the silhouette residual among candidates"
            _bottle_body(F, S, H, step, ini, n, linear, H - rest - best)


def _bottle_body(F, S, H, step, ini, n, linear, bt):
    """Profiles of the body between the base and its top `bt`: stations in Z, sizes read there."""
    if n == 1:
        ini.set("width_0", 2 * F.mean_over(0.05 * bt, 0.95 * bt), "front", "median half-width of the body x 2")
        ini.set("depth_0", 2 * S.mean_over(0.05 * bt, 0.95 * bt), "right", "median half-depth of the body x 2")
        return
    zs = [0.0]
    if n > 2:
        if linear:
            cand = combined_changes(F, S, step, MIN_GAP * 0.8, bt - MIN_GAP * 0.8)
            cand = sorted(cand, key=lambda t: -t[1])[: n - 2]
            inner = sorted(z for z, _ in cand)
            how = "slope change walking up the front and side profiles"
        else:
            inner = extrema_stations(F, S, step, bt, n - 2)
            how = "turning point of the front or side profile (smooth loft station)"
        while len(inner) < n - 2:  # too few features: fill the widest gap
            b = [0.0] + inner + [bt]
            k = int(np.argmax(np.diff(b)))
            inner = sorted(inner + [(b[k] + b[k + 1]) / 2])
            how += "; some stations spread evenly (no feature found)"
        for k, z in enumerate(inner, start=1):
            ini.set(f"z_{k}", z, "front", how, z)
        zs += inner
    zs.append(bt)
    for k, z in enumerate(zs):
        zr = min(max(z, 0.3), H - 0.3)
        if k == 0:
            a = end_value(F, 0.3, min(0.3 + 3.0, zs[1] - 0.5), 0.0) if linear else F.at(0.3)
            b = end_value(S, 0.3, min(0.3 + 3.0, zs[1] - 0.5), 0.0) if linear else S.at(0.3)
        else:
            a, b = F.at(zr), S.at(zr)
        ini.set(f"width_{k}", 2 * a, "front", f"half-width at profile {k} x 2", z)
        ini.set(f"depth_{k}", 2 * b, "right", f"half-depth at profile {k} x 2", z)


#: The readers of first values, by the name an archetype's recipe gives
#: (``catalog.recipe.READER_NAMES``): ``reader(arch, F, S, H, step, ini, cost)``.
READERS = {"envelope": _envelope, "box": _box, "lidded_box": _lidded_box, "bulged_box": _bulged_box,
           "tube": _tube, "bottle": _bottle}
