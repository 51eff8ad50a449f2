"""First measurement of each archetype's parameters from its half-profiles (paper, section 3.4).

The derivative analysis walks up the half-front profile from the base and looks for slope
changes, the slope taken over a step of pixels set per archetype (`STEP_PX`): they place the
archetype's reference geometries (profiles, seal bands, cap and neck, lid) in Z. Each
primitive's X size is then read on the front profile and its Y size on the side profile at
the same Z. Every value is traced to its view and feature; the least-squares refinement
(`pipeline.measure.fit`) starts from these values.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.measure.errors import UnmeasurableError
from pipeline.measure.silhouette import Profile

#: Slope step of the derivative analysis, pixels, per macro family (paper: 5 to 10 px, by the
#: complexity of the archetype's shape); `step_px(code)` gives an archetype's.
STEP_PX = {"01": 8, "02": 10, "03": 6, "04": 8, "05": 6}


def step_px(code: str) -> int:
    return STEP_PX[code[:2]]


@dataclass
class Initial:
    """First values (mm) and where each came from."""

    values: dict[str, float] = field(default_factory=dict)
    trace: dict[str, dict] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def set(self, name: str, value: float, view: str, feature: str, z: float | None = None) -> None:
        self.values[name] = float(value)
        t = {"view": view, "feature": feature}
        if z is not None:
            t["z_mm"] = round(float(z), 3)
        self.trace[name] = t


# ------------------------------------------------------------------ derivative analysis

def slopes(prof: Profile, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(z, slope below, slope above) at each row: dhalf/dz over `step` rows on either side."""
    h, z = prof.half, prof.z
    n = len(z)
    i = np.arange(n)
    lo = np.clip(i - step, 0, n - 1)
    hi = np.clip(i + step, 0, n - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        sb = np.where(i > lo, (h[i] - h[lo]) / (z[i] - z[lo]), 0.0)
        sa = np.where(hi > i, (h[hi] - h[i]) / (z[hi] - z[i]), 0.0)
    return z, np.nan_to_num(sb), np.nan_to_num(sa)


def slope_changes(prof: Profile, step: int, z_lo: float = -np.inf, z_hi: float = np.inf,
                  thresh: float = 0.08) -> list[tuple[float, float]]:
    """Slope changes walking up from the base: (z, |change of slope|) at the local maxima of
    the change above `thresh`, at least `step` rows apart, within [z_lo, z_hi]."""
    z, sb, sa = slopes(prof, step)
    c = np.abs(np.clip(sa, -20, 20) - np.clip(sb, -20, 20))
    c[:step] = 0
    c[len(c) - step:] = 0
    out = []
    order = np.argsort(-c)
    taken = np.zeros(len(c), bool)
    for i in order:
        if c[i] < thresh:
            break
        if taken[max(0, i - step):i + step + 1].any():
            continue
        taken[i] = True
        if z_lo <= z[i] <= z_hi:
            out.append((float(z[i]), float(c[i])))
    return sorted(out)


def combined_changes(F: Profile, S: Profile, step: int, z_lo: float, z_hi: float, thresh: float = 0.06):
    """Slope changes seen in either the front or the side profile, merged (within `step` rows)."""
    cand = slope_changes(F, step, z_lo, z_hi, thresh) + slope_changes(S, step, z_lo, z_hi, thresh)
    cand.sort(key=lambda t: -t[1])
    out: list[tuple[float, float]] = []
    tol = step * F.mm_per_px * 1.5
    for z, c in cand:
        for k, (z2, c2) in enumerate(out):
            if abs(z - z2) < tol:
                out[k] = (z2, c2 + c)
                break
        else:
            out.append((z, c))
    return out


def walk_down_until(prof: Profile, z_from: float, cond) -> float | None:
    """Highest z below `z_from` where cond(half) holds (walking down from z_from)."""
    sel = np.flatnonzero(prof.z < z_from)[::-1]
    for i in sel:
        if cond(prof.half[i]):
            return float(prof.z[i])
    return None


def walk_up_until(prof: Profile, z_from: float, cond) -> float | None:
    sel = np.flatnonzero(prof.z > z_from)
    for i in sel:
        if cond(prof.half[i]):
            return float(prof.z[i])
    return None


def end_value(prof: Profile, z0: float, z1: float, at: float) -> float:
    """Half-size at `at` from a straight line fitted over [z0, z1] (reads a primitive's size
    at its end, where the corner rows of the silhouette are unreliable)."""
    sel = (prof.z >= min(z0, z1)) & (prof.z <= max(z0, z1))
    if sel.sum() < 3:
        return float(prof.at(at))
    k, b = np.polyfit(prof.z[sel], prof.half[sel], 1)
    return float(k * at + b)


# ------------------------------------------------------------------ families

def measure_initial(arch, F: Profile, S: Profile, cost=None) -> Initial:
    """First values of every front/side parameter of archetype `arch`. ``cost(values)`` (the
    refinement's objective) picks among candidate heights of a bottle's apical part where the
    slope change that marks it is weak (smooth shoulder, dome, cone)."""
    fam = arch.family
    ini = Initial()
    step = step_px(arch.code)
    H = F.height
    ini.set("height", H, "front", "top edge of the silhouette above its base")
    if fam == "01":
        _envelope(arch, F, S, H, step, ini)
    elif fam == "02":
        _box(arch, F, S, H, step, ini, cost)
    elif fam == "03":
        _tube(arch, F, S, H, step, ini)
        if cost is not None:  # where the body eases into the crimp is a weak feature
            _grid(arch, ini, cost, "crimp_height", np.linspace(3.0, min(20.0, 0.12 * H), 15))
    else:
        _bottle(arch, F, S, H, step, ini, cost)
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


def _envelope(arch, F, S, H, step, ini):
    standup = arch.code.endswith("02")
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


def _box(arch, F, S, H, step, ini, cost=None):
    code = arch.code
    ch = slope_changes(F, step, 2.0, H - 2.0, thresh=0.1)
    if code in ("020103", "020104"):
        _lidded_box(arch, F, S, H, step, ini, cost, ch)
        return
    ini.set("width", 2 * F.mean_over(0.05 * H, 0.95 * H), "front", "median half-width of the walls x 2")
    ini.set("depth", 2 * S.mean_over(0.05 * H, 0.95 * H), "right", "median half-depth of the walls x 2")
    if code == "020201":
        # faces bowing out most at mid-height: the corners show at the base and the top rows
        for size, bulge, P, view in (("width", "bulge_side", F, "front"), ("depth", "bulge_front", S, "right")):
            ends = 0.5 * (P.mean_over(0.3, 1.5) + P.mean_over(H - 1.5, H - 0.3))
            ini.set(size, 2 * ends, view, "half-size at the base and top rows (the edges) x 2")
            mid = P.mean_over(0.45 * H, 0.55 * H)
            ini.set(bulge, max(mid - ends, 0.0), view, "half-size at mid-height minus at the edges", H / 2)
    elif code == "020102":
        ini.set("corner_radius", 5.0, "top", "rounded corner of the top outline (fitted)")


#: A lid's foot is searched among this many evenly spread heights besides the slope changes.
LID_GRID = 16


def _lid_values(code: str, F: Profile, S: Profile, H: float, step: int, z_wall: float) -> dict[str, float]:
    """A lidded box's first values with the walls' top (the lid's foot) at ``z_wall``."""
    s = F.mm_per_px
    v = {"width": 2 * F.mean_over(0.05 * z_wall, 0.95 * z_wall), "depth": 2 * S.mean_over(0.05 * z_wall, 0.95 * z_wall),
         "lid_height": H - z_wall}
    if code == "020103":
        v["lid_top_width"] = 2 * end_value(F, z_wall + step * s, H - 1.0, H)
        v["lid_top_depth"] = 2 * end_value(S, z_wall + step * s, H - 1.0, H)
    return v


def _lidded_box(arch, F, S, H, step, ini, cost, ch) -> None:
    """A box with a tapered or arched lid: the lid's foot is where the walls end. On a
    reconstruction the first slope change walking up can be the hull's bevel at the base, so
    (given the refinement's ``cost``) every slope change of the front profile and an even grid of
    heights are tried as the foot, each with the sizes read below it, and the one whose model fits
    the silhouettes best is kept."""
    code = arch.code
    what = "lid" if code == "020103" else "arch"
    first = ch[0][0] if ch else 0.8 * H
    how = f"first slope change walking up: the {what} starts"
    z_wall, vals = first, _lid_values(code, F, S, H, step, first)
    if cost is not None:
        lo = max(2.0, H - 120.0)
        feet = {round(z, 3) for z, _ in ch} | {round(float(z), 3) for z in np.linspace(lo, H - 3.0, LID_GRID)}
        base = arch.defaults()
        best_c = cost({**base, **ini.values, **vals})
        for z in sorted(feet):
            if not 2.0 <= z <= H - 3.0:
                continue
            v = _lid_values(code, F, S, H, step, z)
            c = cost({**base, **ini.values, **v})
            if c < best_c:
                z_wall, vals, best_c = z, v, c
        if z_wall != first:
            how = f"the {what}'s foot among the front profile's slope changes and {LID_GRID} heights, by the silhouette residual"
    ini.set("width", vals["width"], "front", "median half-width of the walls x 2")
    ini.set("depth", vals["depth"], "right", "median half-depth of the walls x 2")
    ini.set("lid_height", vals["lid_height"], "front", how, z_wall)
    if code == "020103":
        ini.set("lid_top_width", vals["lid_top_width"], "front", "taper line at the top edge x 2", H)
        ini.set("lid_top_depth", vals["lid_top_depth"], "right", "taper line at the top edge x 2", H)


def _tube(arch, F, S, H, step, ini):
    flip = arch.code.endswith("02")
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


def _bottle(arch, F, S, H, step, ini, cost=None):
    from catalog.families.bottles import CURVED_TOPS, LINEAR_TOPS, MIN_GAP

    linear = arch.family == "04"
    first, second = int(arch.code[2:4]), int(arch.code[4:6])
    n = first if linear else first + 2
    top = (LINEAR_TOPS if linear else CURVED_TOPS)[second]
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
    grid = {"dome": "dome_height", "cone": "cone_height", "neck_cap": "shoulder_height"}.get(top)
    if cost is not None and grid is not None:
        # the apical part's lower end is a weak feature: also try heights across its range
        from catalog.families._common import top_total

        base = arch.defaults()
        base.update(ini.values)
        rest = top_total(top, base) - base[grid]
        hi = {"dome_height": 0.35, "cone_height": 0.35, "shoulder_height": 0.22}[grid] * H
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
    from catalog.families.bottles import MIN_GAP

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
            inner = _extrema_stations(F, S, step, bt, n - 2)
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


TOP_EDGE_MM = 1.5
"""Rows under a silhouette's top edge that a visual hull rounds off (what is left of a roof that
`roof_start` walked down, or a rounding it does not count as one): a flat-topped body's top size is
read below them."""


def top_half(P: Profile, bt: float) -> float:
    """Half-size of a body at its top ``bt``: on the profile 0.3 mm under it, or, where the body ends
    at the silhouette's top edge, on the straight line fitted over the 2.5 mm under `TOP_EDGE_MM`."""
    if bt > P.z_top - TOP_EDGE_MM:
        return end_value(P, bt - TOP_EDGE_MM - 2.5, bt - TOP_EDGE_MM, bt - 0.3)
    return float(P.at(bt - 0.3))


def _extrema_stations(F, S, step, bt, m):
    """Interior stations of a smooth body: turning points (local extrema) of the half-width
    and half-depth, else spread evenly."""
    out = []
    for P in (F, S):
        z, sb, sa = slopes(P, step)
        sel = (z > 6.0) & (z < bt - 6.0)
        turn = np.flatnonzero(sel & (np.sign(sb) != np.sign(sa)) & (np.abs(sb - sa) > 0.02))
        for i in turn:
            if all(abs(z[i] - o) > 6.0 for o in out):
                out.append(float(z[i]))
    if len(out) > m:
        out = out[:m]
    if len(out) < m:
        out = list(np.linspace(0, bt, m + 2)[1:-1]) if not out else out
    return sorted(out)


def _pchip_slopes(z: np.ndarray, y: np.ndarray) -> np.ndarray:
    """PCHIP knot slopes (scipy's `PchipInterpolator` rule) of many knot sets at once:
    ``z``, ``y`` (c, k) -> (c, k)."""
    h = np.diff(z, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):  # coincident knots: the caller drops them
        delta = np.diff(y, axis=1) / h
        w1 = 2 * h[:, 1:] + h[:, :-1]
        w2 = h[:, 1:] + 2 * h[:, :-1]
        hm = (w1 + w2) / (w1 / delta[:, :-1] + w2 / delta[:, 1:])
    d = np.zeros_like(y)
    same = (np.sign(delta[:, :-1]) * np.sign(delta[:, 1:])) > 0
    d[:, 1:-1] = np.where(same, hm, 0.0)

    def edge(h0, h1, m0, m1):
        with np.errstate(divide="ignore", invalid="ignore"):
            e = ((2 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
        e = np.where(np.sign(e) != np.sign(m0), 0.0, e)
        return np.where((np.sign(m0) != np.sign(m1)) & (np.abs(e) > 3 * np.abs(m0)), 3 * m0, e)

    if y.shape[1] > 2:
        d[:, 0] = edge(h[:, 0], h[:, 1], delta[:, 0], delta[:, 1])
        d[:, -1] = edge(h[:, -1], h[:, -2], delta[:, -1], delta[:, -2])
    else:
        d[:, 0] = d[:, -1] = delta[:, 0]
    return d


def smooth_station_search(F: Profile, S: Profile, bt: float, m: int, min_gap: float = 6.0,
                          n_grid: int | None = None, linear: bool = False) -> tuple[list[float], float]:
    """Heights of the ``m`` interior stations of a smooth (PCHIP) body between the base and
    ``bt`` that best explain the half-profiles, the sizes read on the profiles at the stations:
    (heights, robust cost). The body the stations make is the catalog's own (PCHIP through the
    stations, sampled `SMOOTH_PER_INTERVAL` times per interval, rings joined linearly; with
    ``linear``, a linear bottle's straight walls between the stations), so no model is built:
    every set of a grid of station heights at once, then each station moved alone on finer
    steps."""
    import itertools

    from catalog.families._common import SMOOTH_PER_INTERVAL

    # a body that ends at the silhouette's top (a flat top) ends in the rows a hull rounds off
    # or roofs over: its top size is read on the straight line below them, and they are left out
    flat = bt > F.z_top - TOP_EDGE_MM
    sel = (F.z > 0.3) & (F.z < bt - (TOP_EDGE_MM if flat else 0.3))
    zq = F.z[sel]
    if m <= 0 or zq.size < 10 or bt < (m + 1) * min_gap:
        return [], np.inf
    hf, hs = F.half[sel], S.at(zq)
    k = max(1, zq.size // 200)  # ~200 rows: the search only places the stations
    zq, hf, hs = zq[::k], hf[::k], hs[::k]
    ends = ((float(F.at(0.3)), float(S.at(0.3))), (top_half(F, bt), top_half(S, bt)))
    t = np.linspace(0.0, 1.0, SMOOTH_PER_INTERVAL + 1)[:-1]
    h00, h10 = 2 * t**3 - 3 * t**2 + 1, t**3 - 2 * t**2 + t
    h01, h11 = -2 * t**3 + 3 * t**2, t**3 - t**2

    def costs(zs: np.ndarray) -> np.ndarray:
        """Robust cost of each station set ``zs`` (c, m)."""
        c = len(zs)
        z = np.column_stack([np.zeros(c), zs, np.full(c, bt)])
        out = np.zeros(c)
        bad = np.any(np.diff(z, axis=1) < min_gap * 0.8, axis=1)
        for P, h_meas, (e0, e1) in ((F, hf, (ends[0][0], ends[1][0])), (S, hs, (ends[0][1], ends[1][1]))):
            y = np.column_stack([np.full(c, e0), P.at(zs), np.full(c, e1)])
            if linear:  # straight walls: the stations themselves
                nodes_z, nodes_y = z, y
            else:
                d = _pchip_slopes(z, y)
                hk = np.diff(z, axis=1)[:, :, None]
                nodes_z = (z[:, :-1, None] + hk * t).reshape(c, -1)
                nodes_y = (h00 * y[:, :-1, None] + h10 * hk * d[:, :-1, None] + h01 * y[:, 1:, None]
                           + h11 * hk * d[:, 1:, None]).reshape(c, -1)
                nodes_z = np.column_stack([nodes_z, z[:, -1]])
                nodes_y = np.column_stack([nodes_y, y[:, -1]])
            for i in np.flatnonzero(~bad):
                r = (np.interp(zq, nodes_z[i], nodes_y[i]) - h_meas) / 0.15
                out[i] += np.sum(np.sqrt(1 + r * r) - 1)
        out[bad] = np.inf
        return out

    n_grid = n_grid or {1: 60, 2: 36, 3: 22}.get(m, 14)
    grid = np.linspace(min_gap * 0.8, bt - min_gap * 0.8, n_grid)
    combos = np.array(list(itertools.combinations(grid, m)), float)
    if combos.size == 0:
        return [], np.inf
    cs = costs(combos)
    i = int(np.argmin(cs))
    best, best_c = combos[i], float(cs[i])
    if not np.isfinite(best_c):
        return [], np.inf
    step = float(grid[1] - grid[0]) if len(grid) > 1 else 2.0
    while step > 0.1:  # each station alone, both ways, all trials at once
        trials = np.repeat(best[None, :], 2 * m, axis=0)
        for j in range(m):
            trials[2 * j, j] -= step
            trials[2 * j + 1, j] += step
        tc = costs(trials)
        j = int(np.argmin(tc))
        if tc[j] < best_c:
            best, best_c = trials[j], float(tc[j])
        else:
            step /= 2
    return sorted(float(z) for z in best), best_c
