"""A bottle body's profile stations: its top size read under the rows a hull rounds off, the
turning points of a smooth body's profiles, and the search for the station heights that best
explain the half-profiles (the catalog's own PCHIP or straight walls through them, no model built)."""
from __future__ import annotations

import itertools

import numpy as np

from catalog.families._common import SMOOTH_PER_INTERVAL
from pipeline.measure.derivative import end_value, slopes
from pipeline.measure.silhouette import Profile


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


def extrema_stations(F, S, step, bt, m):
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


def pchip_slopes(z: np.ndarray, y: np.ndarray) -> np.ndarray:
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
                d = pchip_slopes(z, y)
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
