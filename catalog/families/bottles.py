"""Families 04 (linear bottle) and 05 (curved bottle).

First-level features: how many closed profiles stand along the vertical axis and how they
connect: straight (ruled) lofts for linear bottles, one smooth loft for curved ones.
Second-level features: the apical part (flat, neck and cap, dome, cone).
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
from scipy.interpolate import PchipInterpolator

from catalog.archetype import Archetype
from catalog.params import Accept, Bound, ParamSchema, visible_mm
from catalog.recipe import MeasureRecipe
from catalog.sections import SuperEllipse
from catalog.shape import Run, Stack
from catalog.families._common import (
    TOP_NAMES, F, S, T, P, smooth_body, top_heights, top_overall, top_params, top_runs, top_total,
)

# Defaults that look like real bottles, base to top, per profile count: (width, depth).
_DEFAULT_PROFILES = {
    1: [(70, 45)],
    2: [(70, 45), (58, 38)],
    3: [(66, 44), (74, 48), (60, 40)],
    4: [(62, 42), (74, 48), (66, 44), (56, 38)],
    5: [(60, 40), (72, 47), (64, 42), (70, 46), (54, 36)],
}
MIN_GAP = 6.0    # mm between profile stations
#: The parameter that sets the apical part's height, per kind of top (a flat top has none).
APICAL_HEIGHT = {"dome": "dome_height", "cone": "cone_height", "neck_cap": "shoulder_height"}
MAX_STEP = 1.45  # largest size ratio between neighbouring profiles
MAX_SLOPE = 1.6  # largest change of half-size per mm of height between profiles (about 58 degrees)


def _body_params(n: int) -> list:
    """Profile sizes, base to top; neighbouring profiles differ by at most MAX_STEP."""
    prof = _DEFAULT_PROFILES[n]
    out = []
    for k, (w, d) in enumerate(prof):
        if k == 0:
            wlo = whi = dlo = None
        else:
            wlo = Bound(lambda p, k=k: p[f"width_{k - 1}"] / MAX_STEP, f"at least width_{k - 1} / {MAX_STEP:g}")
            whi = Bound(lambda p, k=k: p[f"width_{k - 1}"] * MAX_STEP, f"at most width_{k - 1} x {MAX_STEP:g}")
            dlo = Bound(lambda p, k=k: p[f"depth_{k - 1}"] / MAX_STEP, f"at least depth_{k - 1} / {MAX_STEP:g}")
        dhi = Bound(
            (lambda p, k=k: p[f"width_{k}"]) if k == 0 else (lambda p, k=k: min(p[f"width_{k}"], p[f"depth_{k - 1}"] * MAX_STEP)),
            f"no deeper than width_{k} (the front view shows the wider side)" + (f" and at most depth_{k - 1} x {MAX_STEP:g}" if k else ""),
        )
        out.append(P(f"width_{k}", 24, 150, w, F, f"width of profile {k} (X)", lo_b=wlo, hi_b=whi))
        out.append(P(f"depth_{k}", 14, 150, d, S, f"depth of profile {k} (Y)", lo_b=dlo, hi_b=dhi))
    return out


def _gap(p: Mapping[str, float], k: int) -> float:
    """Least height between profiles k - 1 and k: MIN_GAP, or what keeps the wall under MAX_SLOPE."""
    dw = abs(p[f"width_{k}"] - p[f"width_{k - 1}"]) / 2
    dd = abs(p[f"depth_{k}"] - p[f"depth_{k - 1}"]) / 2
    return max(MIN_GAP, max(dw, dd) / MAX_SLOPE)


def _z_params(n: int, top: str) -> list:
    out = []
    for k in range(1, n - 1):
        frac = k / (n - 1)

        def lo(p, k=k):
            return (p[f"z_{k - 1}"] if k > 1 else 0.0) + _gap(p, k)

        def hi(p, k=k, n=n):
            return body_top(p, top) - sum(_gap(p, j) for j in range(k + 1, n))

        out.append(P(f"z_{k}", MIN_GAP, 400, round(frac * 140, 1), F, f"height of profile {k} above the base",
                     lo_b=Bound(lo, f"above z_{k - 1} by the gap that keeps the wall under {MAX_SLOPE:g} mm per mm"),
                     hi_b=Bound(hi, "below the profiles above it by the same gaps")))
    if n == 2:
        # no free station: the body itself must be tall enough for its taper
        pass
    return out


def body_top(p: Mapping[str, float], top: str) -> float:
    return p["height"] - top_total(top, p)


def _stations(p: Mapping[str, float], n: int, top: str):
    zs = [0.0] + [p[f"z_{k}"] for k in range(1, n - 1)] + [body_top(p, top)]
    if n == 1:
        zs = [0.0, body_top(p, top)]
        w = [p["width_0"]] * 2
        d = [p["depth_0"]] * 2
    else:
        w = [p[f"width_{k}"] for k in range(n)]
        d = [p[f"depth_{k}"] for k in range(n)]
    return zs, w, d


def _make(n: int, top: str, linear: bool):
    def make(p: Mapping[str, float]) -> Stack:
        zs, w, d = _stations(p, n, top)
        sq = p["squareness"]
        if linear:
            body = [Run("ruled", [(z, SuperEllipse(wi / 2, di / 2, sq)) for z, wi, di in zip(zs, w, d)])]
        else:
            body = smooth_body(zs, [x / 2 for x in w], [x / 2 for x in d],
                               section=lambda a, b: SuperEllipse(a, b, sq))
        body = body if isinstance(body, list) else [body]
        top_sec = body[-1].stations[-1][1]
        return Stack(body + top_runs(top, p, zs[-1], top_sec, smooth_shoulder=not linear))

    return make


def _overall(n: int, top: str):
    def overall(p: Mapping[str, float]):
        _, w, d = _stations(p, n, top)
        tw, td = top_overall(top, p)
        return max(max(w), tw), max(max(d), td), p["height"]

    return overall


def _circular(n: int, linear: bool):
    def circular(p: dict) -> dict:
        q = dict(p)
        for k in range(n):
            if f"width_{k}" in q:
                q[f"depth_{k}"] = q[f"width_{k}"]
        if "squareness" in q:
            q["squareness"] = 2.0
        return q

    return circular


# Sampling predicate (random products only): the first-level and second-level features must
# show in the outline, as the paper's derivative analysis of the silhouettes sees them.
MIN_STATION_SHARE = 0.08  # least height between neighbouring profiles, share of the body height


def profile_deviations(p: Mapping[str, float], n: int, top: str, linear: bool) -> list[float]:
    """How far each profile that defines the body lies from the body the other profiles make,
    mm (the larger of half-width and half-depth): for 2 profiles the taper between them; for
    more, each intermediate profile against the straight line between its neighbours (linear)
    or the smooth curve through all the others (curved). Empty for 1 profile."""
    zs, w, d = _stations(p, n, top)
    if n == 1:
        return []
    zs = np.asarray(zs, float)
    a, b = np.asarray(w, float) / 2, np.asarray(d, float) / 2
    if n == 2:
        return [float(max(abs(a[1] - a[0]), abs(b[1] - b[0])))]
    out = []
    for k in range(1, n - 1):
        if linear:
            t = (zs[k] - zs[k - 1]) / (zs[k + 1] - zs[k - 1])
            ea, eb = a[k - 1] + t * (a[k + 1] - a[k - 1]), b[k - 1] + t * (b[k + 1] - b[k - 1])
        else:
            rest = [j for j in range(n) if j != k]
            ea = float(PchipInterpolator(zs[rest], a[rest])(zs[k]))
            eb = float(PchipInterpolator(zs[rest], b[rest])(zs[k]))
        out.append(float(max(abs(a[k] - ea), abs(b[k] - eb))))
    return out


def _visible(n: int, top: str, linear: bool):
    def accept(p: Mapping[str, float]) -> bool:
        w, d, h = _overall(n, top)(p)
        v = visible_mm(max(w, d, h))
        zs, ws, ds = _stations(p, n, top)
        if n > 2 and min(np.diff(zs)) < MIN_STATION_SHARE * zs[-1]:
            return False
        if any(x < v for x in profile_deviations(p, n, top, linear)):
            return False
        inner = min(ws[-1], ds[-1])
        if top == "dome":
            return p["dome_height"] >= v
        if top == "cone":
            return p["cone_height"] >= v and (inner - p["tip_diameter"]) / 2 >= v
        if top == "neck_cap":
            return (ws[-1] - max(p["neck_diameter"], p["cap_diameter"])) / 2 >= v
        return True

    return Accept(accept, f"every profile moves the outline by at least max({visible_mm(0):g} mm, 2% of the largest "
                          f"size) against the body the others make, profiles at least {MIN_STATION_SHARE:g} of the "
                          f"body height apart, the apical part as visible")


def _archetype(family: str, first: int, second: int, n: int, top: str, linear: bool) -> Archetype:
    code = f"{family}{first:02d}{second:02d}"
    params = [P("height", 60, 320, 190, F, "overall height, base to the top of the apical part")]
    # linear bottles are squarish by default, curved ones elliptical; both take any exponent
    # (a real curved bottle, a mustard squeeze bottle say, is often squarer than an ellipse)
    # (a smooth loft through squarer sections than 3.5 overshoots its stations in the CAD model)
    params.append(P("squareness", 2.0, 5.0 if linear else 3.5, 3.0 if linear else 2.0, T,
                    "section exponent: 2 ellipse, larger squarer (superellipse)", unit="1"))
    params += _body_params(n)
    params += top_params(top, f"width_{n - 1}", f"depth_{n - 1}")
    params += top_heights(top, f"width_{n - 1}", f"depth_{n - 1}", smooth_shoulder=not linear)
    params += _z_params(n, top)
    kind = "linear" if linear else "curved"
    if n == 1:
        first_desc = "one profile extruded straight up"
    elif linear:
        first_desc = f"{n} profiles joined by straight (ruled) surfaces"
    else:
        first_desc = f"{n} (super)elliptical profiles joined by one smooth loft"
    return Archetype(
        code=code,
        name=f"{kind} bottle, {n} profile{'s' if n > 1 else ''}, {TOP_NAMES[top]}",
        description=f"{first_desc}; {TOP_NAMES[top]}.",
        schema=ParamSchema(tuple(params), accept=_visible(n, top, linear)),
        make=_make(n, top, linear),
        overall=_overall(n, top),
        first_level=first_desc,
        second_level=TOP_NAMES[top],
        circular=_circular(n, linear),
        recipe=MeasureRecipe("bottle", step_px=8 if linear else 6, options={"profiles": n, "top": top},
                             stations="linear" if linear else "smooth", apical=APICAL_HEIGHT.get(top), rim=True),
    )


# 04: first level 01..05 = 1..5 profiles; second level 01 flat, 02 neck and cap, 03 dome.
LINEAR_TOPS = {1: "flat", 2: "neck_cap", 3: "dome"}
# 05: first level 01..03 = 3..5 elliptical profiles; second level 01 flat, 02 neck and cap,
# 03 dome, 04 cone.
CURVED_TOPS = {1: "flat", 2: "neck_cap", 3: "dome", 4: "cone"}

ARCHETYPES = [
    _archetype("04", first, second, first, top, linear=True)
    for first in range(1, 6)
    for second, top in LINEAR_TOPS.items()
] + [
    _archetype("05", first, second, first + 2, top, linear=False)
    for first in range(1, 4)
    for second, top in CURVED_TOPS.items()
]
