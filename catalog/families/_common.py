"""Pieces that several families share: apical parts (flat, dome, neck and cap, cone) and
smooth profiles through measured stations."""
from __future__ import annotations

from typing import Mapping

import numpy as np
from scipy.interpolate import PchipInterpolator

from catalog.params import Bound, Param, View
from catalog.sections import Ellipse
from catalog.shape import Run

F, S, T = View.FRONT, View.SIDE, View.TOP

# Sections of a smooth run per interval between measured stations.
SMOOTH_PER_INTERVAL = 4
# Sections of a dome or a rounded shoulder.
DOME_SECTIONS = 9
# Relative size of the flat left at the pole of a dome (a loft cannot end in a point).
DOME_POLE = 0.04


def P(name, lo, hi, default, view, doc="", lo_b=None, hi_b=None, unit="mm") -> Param:
    return Param(name, float(lo), float(hi), float(default), view, doc, unit, lo_b, hi_b)


def smooth_body(zs, halves_a, halves_b, section=Ellipse) -> list[Run]:
    """Smooth wall through stations (z, a, b), shape-preserving (PCHIP: no section is wider
    than the widest measured one). One loft per interval between stations, each through
    evenly spaced sections of that interval's cubic: a single loft through unevenly spaced
    sections overshoots them."""
    zs = np.asarray(zs, float)
    fa = PchipInterpolator(zs, halves_a)
    fb = PchipInterpolator(zs, halves_b)
    runs = []
    for z0, z1 in zip(zs, zs[1:]):
        z_s = np.linspace(z0, z1, SMOOTH_PER_INTERVAL + 1)
        a_s, b_s = fa(z_s), fb(z_s)
        runs.append(Run("smooth", [(float(z), section(float(a), float(b))) for z, a, b in zip(z_s, a_s, b_s)]))
    return runs


# ---------------------------------------------------------------- apical parts
# Each: (params it adds, height it takes, builder(params, z_base, top_section) -> list[Run]).

def _min_half(sec) -> float:
    a, b = sec.half_extents
    return min(a, b)


def top_params(kind: str, last_w: str, last_d: str) -> list[Param]:
    """Parameters of the apical part; `last_w`/`last_d` name the top profile's width/depth."""
    inner = lambda p: min(p[last_w], p[last_d])  # noqa: E731
    if kind == "flat":
        return []
    if kind == "dome":
        return []  # its height is declared with the body heights (see top_heights)
    if kind == "neck_cap":
        return [
            P("neck_diameter", 6, 60, 24, F, "neck outer diameter",
              hi_b=Bound(lambda p: inner(p) - 4, "narrower than the top profile by at least 4 mm")),
            P("cap_diameter", 6, 70, 28, F, "cap outer diameter",
              lo_b=Bound(lambda p: p["neck_diameter"], "no narrower than the neck"),
              hi_b=Bound(lambda p: max(p["neck_diameter"], inner(p)), "no wider than the top profile's smaller size")),
        ]
    if kind == "cone":
        return [
            P("tip_diameter", 4, 40, 12, F, "diameter of the flat at the cone's tip",
              hi_b=Bound(lambda p: inner(p) - 4, "narrower than the top profile by at least 4 mm")),
        ]
    raise ValueError(kind)


def top_heights(kind: str, last_w: str = "", last_d: str = "", smooth_shoulder: bool = False) -> list[Param]:
    """Height parameters of the apical part (names as TOP_HEIGHT_NAMES). Lower bounds keep
    domes and rounded shoulders steep enough to loft."""
    frac = lambda f, what: Bound(lambda p: f * p["height"], f"at most {f:g} of the height ({what})")  # noqa: E731
    if kind == "flat":
        return []
    if kind == "dome":
        return [P("dome_height", 4, 80, 25, F, "height of the ellipsoidal top", hi_b=frac(0.35, "dome"),
                  lo_b=Bound(lambda p: 0.15 * p[last_w], f"at least 0.15 of {last_w}, so the dome can be lofted"))]
    if kind == "neck_cap":
        sh_lo = None
        if smooth_shoulder:
            sh_lo = Bound(lambda p: 0.35 * (p[last_w] - p["neck_diameter"]) / 2,
                          f"at least 0.35 of the shoulder's run from {last_w} to the neck")
        return [
            P("shoulder_height", 4, 60, 25, F, "height from the body's top profile to the neck", hi_b=frac(0.22, "shoulder"), lo_b=sh_lo),
            P("neck_height", 2, 40, 8, F, "visible neck height under the cap", hi_b=frac(0.1, "neck")),
            P("cap_height", 4, 50, 18, F, "cap height", hi_b=frac(0.14, "cap")),
        ]
    if kind == "cone":
        return [P("cone_height", 4, 80, 30, F, "height of the straight cone to the tip", hi_b=frac(0.35, "cone"))]
    raise ValueError(kind)


TOP_HEIGHT_NAMES = {
    "flat": (),
    "dome": ("dome_height",),
    "neck_cap": ("shoulder_height", "neck_height", "cap_height"),
    "cone": ("cone_height",),
}


def top_total(kind: str, p: Mapping[str, float]) -> float:
    """Height the apical part takes above the body's top profile, mm."""
    return sum(p[name] for name in TOP_HEIGHT_NAMES[kind])


def top_runs(kind: str, p: Mapping[str, float], z0: float, sec, smooth_shoulder: bool) -> list[Run]:
    """Runs of the apical part standing on section `sec` at height `z0`."""
    if kind == "flat":
        return []
    if kind == "dome":
        h = p["dome_height"]
        phi = np.linspace(0, np.pi / 2, DOME_SECTIONS)
        st = [(z0 + h * np.sin(f), sec.scaled(max(np.cos(f), DOME_POLE))) for f in phi]
        st[-1] = (z0 + h, sec.scaled(DOME_POLE))
        return [Run("smooth", st)]
    if kind == "cone":
        r = p["tip_diameter"] / 2
        return [Run("ruled", [(z0, sec), (z0 + p["cone_height"], Ellipse(r, r))])]
    if kind == "neck_cap":
        rn, rc = p["neck_diameter"] / 2, p["cap_diameter"] / 2
        z1 = z0 + p["shoulder_height"]
        z2 = z1 + p["neck_height"]
        z3 = z2 + p["cap_height"]
        neck = Ellipse(rn, rn)
        runs = []
        if smooth_shoulder:
            a, b = sec.half_extents
            phi = np.linspace(0, np.pi / 2, DOME_SECTIONS)
            st = [(z0 + (z1 - z0) * np.sin(f), Ellipse(rn + (a - rn) * np.cos(f), rn + (b - rn) * np.cos(f))) for f in phi]
            st[0] = (z0, sec)
            st[-1] = (z1, neck)
            runs.append(Run("smooth", st))
            runs.append(Run("ruled", [(z1, neck), (z2, neck)]))
        else:
            runs.append(Run("ruled", [(z0, sec), (z1, neck), (z2, neck)]))
        cap = Ellipse(rc, rc)
        runs.append(Run("ruled", [(z2, cap), (z3, cap)]))
        return runs
    raise ValueError(kind)


def top_overall(kind: str, p: Mapping[str, float]) -> tuple[float, float]:
    """Largest (width, depth) of the apical part, mm (0 where it adds nothing wider)."""
    if kind == "neck_cap":
        d = max(p["neck_diameter"], p["cap_diameter"])
        return d, d
    return 0.0, 0.0


TOP_NAMES = {
    "flat": "flat top",
    "dome": "domed top",
    "neck_cap": "shoulder, neck and cap",
    "cone": "cone to a small flat",
}
