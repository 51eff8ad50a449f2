"""Family 03: tubes standing on their cap. First level 01: a round body that flattens into a
crimp seal. Second level: the cap (01 round screw cap, 02 oval flip-top cap)."""
from __future__ import annotations

from typing import Mapping

import numpy as np

from catalog.archetype import Archetype
from catalog.params import Accept, Bound, ParamSchema, visible_mm
from catalog.recipe import MeasureRecipe
from catalog.sections import Ellipse
from catalog.shape import Run, Stack
from catalog.families._common import F, S, P

BODY_SECTIONS = 12


def _frac(f: float, what: str) -> Bound:
    return Bound(lambda p: f * p["height"], f"at most {f:g} of the height ({what})")


def _params(flip: bool) -> list:
    out = [P("height", 60, 260, 160, F, "overall height, cap to crimp")]
    if flip:
        out += [
            P("cap_width", 16, 80, 42, F, "flip-top cap width (X)"),
            P("cap_depth", 10, 60, 28, S, "flip-top cap depth (Y)", hi_b=Bound(lambda p: p["cap_width"], "no deeper than wide")),
            P("cap_height", 6, 40, 20, F, "cap height", hi_b=_frac(0.2, "cap")),
        ]
        cap_small = lambda p: p["cap_depth"]  # noqa: E731
    else:
        out += [
            P("cap_diameter", 10, 50, 26, F, "screw cap diameter"),
            P("cap_height", 5, 30, 14, F, "cap height", hi_b=_frac(0.2, "cap")),
        ]
        cap_small = lambda p: p["cap_diameter"]  # noqa: E731
    out += [
        P("nozzle_diameter", 5, 48, 14, F, "diameter where the shoulder meets the cap",
          hi_b=Bound(lambda p: cap_small(p) - 2, "narrower than the cap by at least 2 mm")),
        P("shoulder_height", 3, 30, 8, F, "height of the conical shoulder", hi_b=_frac(0.15, "shoulder")),
        P("body_diameter", 14, 70, 36, S, "diameter of the round part of the body",
          lo_b=Bound(lambda p: p["nozzle_diameter"] + 6, "wider than the nozzle by at least 6 mm")),
        P("crimp_width", 16, 110, 52, F, "width of the flat crimp seal",
          lo_b=Bound(lambda p: p["body_diameter"], "no narrower than the round body"),
          hi_b=Bound(lambda p: 1.6 * p["body_diameter"], "at most 1.6 body diameters (the tube's perimeter)")),
        P("crimp_thickness", 1, 6, 2.5, S, "thickness of the crimp seal",
          hi_b=Bound(lambda p: p["body_diameter"] / 3, "at most a third of the body diameter")),
        P("crimp_height", 3, 20, 9, F, "height of the flat crimp band", hi_b=_frac(0.12, "crimp")),
    ]
    return out


def _make(flip: bool):
    def make(p: Mapping[str, float]) -> Stack:
        ch = p["cap_height"]
        cap = Ellipse(p["cap_width"] / 2, p["cap_depth"] / 2) if flip else Ellipse(p["cap_diameter"] / 2, p["cap_diameter"] / 2)
        rn, R = p["nozzle_diameter"] / 2, p["body_diameter"] / 2
        z_body = ch + p["shoulder_height"]
        z_crimp = p["height"] - p["crimp_height"]
        t = np.linspace(0.0, 1.0, BODY_SECTIONS)
        ease = t * t * (3 - 2 * t)  # round at the shoulder, flat at the crimp, no kinks
        a = R + (p["crimp_width"] / 2 - R) * ease
        b = R + (p["crimp_thickness"] / 2 - R) * ease
        body = [(float(z_body + (z_crimp - z_body) * ti), Ellipse(float(ai), float(bi))) for ti, ai, bi in zip(t, a, b)]
        crimp = body[-1][1]
        return Stack([
            Run("ruled", [(0.0, cap), (ch, cap)]),
            Run("ruled", [(ch, Ellipse(rn, rn)), (z_body, Ellipse(R, R))]),
            Run("smooth", body),
            Run("ruled", [(z_crimp, crimp), (p["height"], crimp)]),
        ])

    return make


def _overall(flip: bool):
    def overall(p: Mapping[str, float]):
        cw, cd = (p["cap_width"], p["cap_depth"]) if flip else (p["cap_diameter"], p["cap_diameter"])
        return max(p["crimp_width"], p["body_diameter"], cw), max(p["body_diameter"], cd, p["crimp_thickness"]), p["height"]

    return overall


# Sampling predicate (random products only): the flip-top cap is visibly oval (the round screw
# cap needs none: the crimp, at least as wide as the body, is what both tubes share).
OVAL_VISIBLE = Accept(lambda p: (p["cap_width"] - p["cap_depth"]) / 2 >= visible_mm(max(_overall(True)(p))),
                      "cap narrower in depth than in width by at least the visible size on each side")

ARCHETYPES = [
    Archetype("030101", "squeeze tube, round screw cap",
              "tube standing on a round screw cap; conical shoulder; round body flattening into a crimp seal.",
              ParamSchema(tuple(_params(False))), _make(False), _overall(False),
              first_level="round body flattening into a crimp", second_level="round screw cap",
              recipe=MeasureRecipe("tube", step_px=6, options={"flip": False})),
    Archetype("030102", "squeeze tube, oval flip-top cap",
              "tube standing on an oval flip-top cap; conical shoulder; round body flattening into a crimp seal.",
              ParamSchema(tuple(_params(True)), accept=OVAL_VISIBLE), _make(True), _overall(True),
              first_level="round body flattening into a crimp", second_level="oval flip-top cap",
              recipe=MeasureRecipe("tube", step_px=6, options={"flip": True})),
]
