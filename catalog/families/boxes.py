"""Family 02: boxes. First level 01: one rectangular profile extruded; second level: the lid
(01 sharp, 02 rounded vertical edges, 03 tapered lid, 04 arched lid). First level 02:
rectangular profiles joined by a smooth loft, the faces bulging between sealed edges (a filled
carton); second level 01: flat top."""
from __future__ import annotations

from typing import Mapping

import numpy as np

from catalog.archetype import Archetype
from catalog.params import Accept, Bound, ParamSchema, visible_mm
from catalog.recipe import MeasureRecipe
from catalog.sections import BulgedRect, Rect, RoundedRect
from catalog.shape import ExtrudedProfile, Run, Stack
from catalog.families._common import F, S, T, P

ARCH_SAMPLES = 15  # interior points of the arched lid's arc (odd: one lies on the crest)


def _base() -> list:
    return [
        P("width", 20, 320, 120, F, "width (X, the wider side)"),
        P("depth", 10, 220, 60, S, "depth (Y)", hi_b=Bound(lambda p: p["width"], "no deeper than wide")),
        P("height", 20, 360, 180, F, "overall height"),
    ]


def _whd(p: Mapping[str, float]):
    return p["width"], p["depth"], p["height"]


def _sharp(p):
    s = Rect(p["width"] / 2, p["depth"] / 2)
    return Stack([Run("ruled", [(0.0, s), (p["height"], s)])])


def _rounded(p):
    s = RoundedRect(p["width"] / 2, p["depth"] / 2, p["corner_radius"])
    return Stack([Run("ruled", [(0.0, s), (p["height"], s)])])


def _tapered(p):
    s = Rect(p["width"] / 2, p["depth"] / 2)
    z1 = p["height"] - p["lid_height"]
    lid = Rect(p["lid_top_width"] / 2, p["lid_top_depth"] / 2)
    return Stack([Run("ruled", [(0.0, s), (z1, s), (p["height"], lid)])])


def arch_profile(width: float, height: float, rise: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Front profile (x, z) of a box whose lid is a circular arc of `rise` over its width,
    counter-clockwise seen from -Y; and the (start, crest, end) indices of the arc."""
    w2 = width / 2
    R = (w2**2 + rise**2) / (2 * rise)
    zc = height - R
    z_wall = height - rise
    th0 = np.arcsin(w2 / R)  # half-angle of the arc
    th = np.linspace(th0, -th0, ARCH_SAMPLES + 2)[1:-1]  # from the right wall to the left
    arc = np.column_stack([R * np.sin(th), zc + R * np.cos(th)])
    pts = np.vstack([[[-w2, 0.0], [w2, 0.0], [w2, z_wall]], arc, [[-w2, z_wall]]])
    crest = 3 + ARCH_SAMPLES // 2
    return pts, (2, crest, 3 + ARCH_SAMPLES)


def _arched(p):
    prof, arc = arch_profile(p["width"], p["height"], p["lid_height"])
    return ExtrudedProfile(prof, p["depth"], arcs=[arc])


BULGE_SECTIONS = 9  # odd: one section at mid-height, where the faces bulge most


def _bulged(p):
    a, b, h = p["width"] / 2, p["depth"] / 2, p["height"]
    zs = np.linspace(0.0, h, BULGE_SECTIONS)
    st = [(float(z), BulgedRect(a, b, p["bulge_side"] * np.sin(np.pi * z / h), p["bulge_front"] * np.sin(np.pi * z / h)))
          for z in zs]
    return Stack([Run("smooth", st)])


def _bulged_overall(p):
    return p["width"] + 2 * p["bulge_side"], p["depth"] + 2 * p["bulge_front"], p["height"]


# Sampling predicates (random products only): the lid or edge that names the archetype must
# show, by at least `visible_mm` of the box's largest size.
def _v(p) -> float:
    return visible_mm(max(_bulged_overall(p)) if "bulge_side" in p else max(_whd(p)))


ROUNDED_VISIBLE = Accept(lambda p: p["corner_radius"] >= max(_v(p), 0.15 * min(p["width"], p["depth"])),
                         "corner radius at least the visible size and 0.15 of the smaller side")
TAPER_VISIBLE = Accept(lambda p: p["lid_height"] >= _v(p) and min(p["width"] - p["lid_top_width"],
                                                                  p["depth"] - p["lid_top_depth"]) / 2 >= _v(p),
                       "lid at least the visible size high and narrower by it on every side")
ARCH_VISIBLE = Accept(lambda p: p["lid_height"] >= _v(p), "arch rising by at least the visible size")
BULGE_VISIBLE = Accept(lambda p: max(p["bulge_front"], p["bulge_side"]) >= max(2.0, _v(p) / 2),
                       "faces bowing out by at least half the visible size (2 mm at least)")

ARCHETYPES = [
    Archetype("020101", "sharp box", "rectangular profile extruded; flat top, sharp edges.",
              ParamSchema(tuple(_base())), _sharp, _whd,
              first_level="one rectangular profile extruded", second_level="flat top, sharp edges",
              recipe=MeasureRecipe("box", step_px=10)),
    Archetype("020102", "rounded-edge box", "rounded-rectangle profile extruded; flat top.",
              ParamSchema(tuple(_base() + [
                  P("corner_radius", 1, 60, 8, T, "radius of the vertical edges (top view)",
                    hi_b=Bound(lambda p: min(p["width"], p["depth"]) / 2 - 1, "less than half the smaller side, minus 1 mm")),
              ]), accept=ROUNDED_VISIBLE), _rounded, _whd,
              first_level="one rounded-rectangle profile extruded", second_level="flat top, rounded vertical edges",
              recipe=MeasureRecipe("box", step_px=10, options={"corner_radius_start_mm": 5.0})),
    Archetype("020103", "box with tapered lid", "rectangular body with a lid that tapers to a smaller flat top.",
              ParamSchema(tuple(_base() + [
                  P("lid_height", 4, 120, 30, F, "height of the tapered part",
                    hi_b=Bound(lambda p: 0.45 * p["height"], "at most 0.45 of the height")),
                  P("lid_top_width", 6, 316, 80, F, "width of the lid's flat top",
                    hi_b=Bound(lambda p: p["width"] - 4, "narrower than the box by at least 4 mm")),
                  P("lid_top_depth", 4, 216, 36, S, "depth of the lid's flat top",
                    hi_b=Bound(lambda p: p["depth"] - 4, "shallower than the box by at least 4 mm")),
              ]), accept=TAPER_VISIBLE), _tapered, _whd,
              first_level="one rectangular profile extruded", second_level="tapered lid",
              recipe=MeasureRecipe("lidded_box", step_px=10, options={"lid": "tapered"}, low_lid=True)),
    Archetype("020104", "box with arched lid", "rectangular body with a lid arched across its width.",
              ParamSchema(tuple(_base() + [
                  P("lid_height", 3, 120, 20, F, "rise of the arch over the side walls",
                    hi_b=Bound(lambda p: min(0.45 * p["height"], p["width"] / 2), "at most 0.45 of the height and half the width")),
              ]), accept=ARCH_VISIBLE), _arched, _whd,
              first_level="one rectangular profile extruded", second_level="arched lid",
              recipe=MeasureRecipe("lidded_box", step_px=10, options={"lid": "arched"})),
    Archetype("020201", "box with bulging faces",
              "carton whose faces bow outward between its edges, most at mid-height; flat top and bottom.",
              ParamSchema(tuple(_base() + [
                  P("bulge_front", 0, 12, 2.5, S, "how far the front and back faces bow out at their middle (Y)",
                    hi_b=Bound(lambda p: 0.12 * p["depth"], "at most 0.12 of the depth")),
                  P("bulge_side", 0, 12, 1.5, F, "how far the side faces bow out at their middle (X)",
                    hi_b=Bound(lambda p: 0.12 * p["depth"], "at most 0.12 of the depth")),
              ]), accept=BULGE_VISIBLE), _bulged, _bulged_overall,
              first_level="rectangular profiles joined by a smooth loft, bulging faces", second_level="flat top",
              recipe=MeasureRecipe("bulged_box", step_px=10)),
]
