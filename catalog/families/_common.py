"""Pieces that several families share: apical parts (flat, dome, neck and cap, cone) and
smooth profiles through measured stations."""
from __future__ import annotations

from typing import Mapping

import numpy as np

from catalog.params import Bound, Param, View
from catalog.sections import Ellipse, SuperEllipse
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


def pchip_at(x, y, xq) -> np.ndarray:
    """``scipy.interpolate.PchipInterpolator(x, y)(xq)`` for one curve, without the cost of
    building the interpolator (the measurement's fit builds models hundreds of times): the same
    knot slopes (Fritsch-Butland weighted harmonic means, scipy's one-sided end rule) and the
    same cubic Hermite pieces. ``x`` strictly increasing (ValueError otherwise)."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if x.ndim != 1 or x.shape != y.shape or len(x) < 2:
        raise ValueError(f"PCHIP needs matching 1-D knots and values, at least 2; got {x.shape} and {y.shape}")
    h = np.diff(x)
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y)) and np.all(h > 0)):
        raise ValueError("`x` must be strictly increasing and finite")
    m = np.diff(y) / h
    d = np.empty_like(y)
    if len(x) == 2:
        d[:] = m[0]
    else:
        w1 = 2 * h[1:] + h[:-1]
        w2 = h[1:] + 2 * h[:-1]
        same = (np.sign(m[1:]) == np.sign(m[:-1])) & (m[1:] != 0) & (m[:-1] != 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            hm = (w1 + w2) / (w1 / m[:-1] + w2 / m[1:])
        d[1:-1] = np.where(same, hm, 0.0)

        def edge(h0, h1, m0, m1):
            e = ((2 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
            if np.sign(e) != np.sign(m0):
                return 0.0
            if np.sign(m0) != np.sign(m1) and abs(e) > 3 * abs(m0):
                return 3 * m0
            return e

        d[0] = edge(h[0], h[1], m[0], m[1])
        d[-1] = edge(h[-1], h[-2], m[-1], m[-2])
    xq = np.asarray(xq, float)
    k = np.clip(np.searchsorted(x, xq, side="right") - 1, 0, len(x) - 2)
    hk = h[k]
    t = (xq - x[k]) / hk
    t2, t3 = t * t, t * t * t
    return ((2 * t3 - 3 * t2 + 1) * y[k] + (t3 - 2 * t2 + t) * hk * d[k]
            + (-2 * t3 + 3 * t2) * y[k + 1] + (t3 - t2) * hk * d[k + 1])


def smooth_body(zs, halves_a, halves_b, section=Ellipse) -> list[Run]:
    """Smooth wall through stations (z, a, b), shape-preserving (PCHIP: no section is wider
    than the widest measured one). One loft per interval between stations, each through
    evenly spaced sections of that interval's cubic: a single loft through unevenly spaced
    sections overshoots them."""
    zs = np.asarray(zs, float)
    z_all = np.concatenate([np.linspace(z0, z1, SMOOTH_PER_INTERVAL + 1) for z0, z1 in zip(zs, zs[1:])])
    a_all, b_all = pchip_at(zs, halves_a, z_all), pchip_at(zs, halves_b, z_all)
    runs = []
    n = SMOOTH_PER_INTERVAL + 1
    for i in range(len(zs) - 1):
        sl = slice(i * n, (i + 1) * n)
        runs.append(Run("smooth", [(float(z), section(float(a), float(b)))
                                   for z, a, b in zip(z_all[sl], a_all[sl], b_all[sl])]))
    return runs


# ---------------------------------------------------------------- apical parts
# Each: (params it adds, height it takes, builder(params, z_base, top_section) -> list[Run]).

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
            n = getattr(sec, "n", 2.0)
            if abs(n - 2.0) < 1e-9:
                st = [(z0 + (z1 - z0) * np.sin(f), Ellipse(rn + (a - rn) * np.cos(f), rn + (b - rn) * np.cos(f))) for f in phi]
                st[-1] = (z1, neck)
            else:  # a squarer body rounds off into the neck: every section a spline (see SuperEllipse)
                st = [(z0 + (z1 - z0) * np.sin(f), SuperEllipse(rn + (a - rn) * np.cos(f), rn + (b - rn) * np.cos(f),
                                                                  2.0 + (n - 2.0) * np.cos(f), spline=True)) for f in phi]
            st[0] = (z0, sec)
            runs.append(Run("smooth", st))
            # the neck joins the shoulder's last section as the same curve (a kernel fuse of a
            # spline circle with an exact one leaves an invalid solid)
            neck = st[-1][1]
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
