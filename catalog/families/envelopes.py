"""Family 01: envelopes (flexible pouches). First level 01: one film body between seals.
Second level: 01 flat pillow pouch (sealed at both ends), 02 stand-up pouch (gusseted base)."""
from __future__ import annotations

from typing import Mapping

import numpy as np

from catalog.archetype import Archetype
from catalog.params import Accept, Bound, ParamSchema, visible_mm
from catalog.recipe import MeasureRecipe
from catalog.sections import Ellipse
from catalog.shape import Run, Stack
from catalog.families._common import F, S, P

BODY_SECTIONS = 13


def _params(standup: bool) -> list:
    return [
        P("width", 50, 320, 150, F, "width of the pouch (X)"),
        P("height", 60, 360, 210, F, "overall height"),
        P("depth", 6, 110, 40 if standup else 24, S,
          "depth of the gusseted base (Y)" if standup else "largest thickness of the filled pouch (Y)",
          hi_b=Bound(lambda p: (0.6 if standup else 0.4) * p["width"], f"at most {0.6 if standup else 0.4:g} of the width")),
        P("seal_height", 3, 25, 10, F, "height of the sealed band" + ("" if standup else "s at top and bottom"),
          hi_b=Bound(lambda p: 0.12 * p["height"], "at most 0.12 of the height")),
        P("seal_thickness", 0.6, 4, 1.5, S, "thickness of the sealed band",
          hi_b=Bound(lambda p: p["depth"] / 2, "at most half the depth")),
    ]


def _make(standup: bool):
    def make(p: Mapping[str, float]) -> Stack:
        a = p["width"] / 2
        ts, D, sh, H = p["seal_thickness"] / 2, p["depth"] / 2, p["seal_height"], p["height"]
        seal = Ellipse(a, ts)
        t = np.linspace(0.0, 1.0, BODY_SECTIONS)
        if standup:
            z0, z1 = 0.0, H - sh
            b = ts + (D - ts) * np.cos(np.pi / 2 * t)
        else:
            z0, z1 = sh, H - sh
            b = ts + (D - ts) * np.sin(np.pi * t)
        body = Run("smooth", [(float(z0 + (z1 - z0) * ti), Ellipse(a, float(bi))) for ti, bi in zip(t, b)])
        runs = [] if standup else [Run("ruled", [(0.0, seal), (sh, seal)])]
        return Stack(runs + [body, Run("ruled", [(z1, seal), (H, seal)])])

    return make


def _overall(p: Mapping[str, float]):
    return p["width"], max(p["depth"], p["seal_thickness"]), p["height"]


# Sampling predicate (random products only): the filled body stands out from the seals, so the
# side view shows the lens (pillow) or the gusset (stand-up).
FILLED_VISIBLE = Accept(lambda p: (p["depth"] - p["seal_thickness"]) / 2 >= visible_mm(max(_overall(p))),
                        "body thicker than the seal by at least the visible size on each side")


def _recipe(standup: bool) -> MeasureRecipe:
    """Film body and seal bands read on the side profile; the seals are what a hull hides."""
    return MeasureRecipe("envelope", step_px=8, options={"standup": standup},
                         held_bands=("seal_height", "seal_thickness"))


ARCHETYPES = [
    Archetype("010101", "flat pillow pouch", "film pouch sealed at top and bottom, filled to a lens-shaped section.",
              ParamSchema(tuple(_params(False)), accept=FILLED_VISIBLE), _make(False), _overall,
              first_level="one film body between seals", second_level="flat seal on top",
              recipe=_recipe(standup=False)),
    Archetype("010102", "stand-up pouch", "film pouch standing on a gusseted elliptical base, sealed flat on top.",
              ParamSchema(tuple(_params(True)), accept=FILLED_VISIBLE), _make(True), _overall,
              first_level="one film body on a gusseted base", second_level="flat seal on top, gusseted base",
              recipe=_recipe(standup=True)),
]
