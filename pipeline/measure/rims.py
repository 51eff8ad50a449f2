"""A rotational product's rolled rim round its top (a can's double seam) and the lid recessed
inside it: `top_rim` finds the rim on the profiles, `recessed_lid` turns the revolve profile's top
end into the lid (``MeasureConfig.recessed_lid``, ``rim_min_mm``, ``rim_max_mm``)."""
from __future__ import annotations

import numpy as np

from pipeline.measure.config import MeasureConfig
from pipeline.measure.silhouette import Profile

#: A rim band is at most this share of the product's height tall (and at most ``rim_max_mm``).
RIM_BAND_SHARE = 0.15
#: The wall's radius is read below the band, down to this many band heights under the top.
RIM_WALL_BANDS = 2.5
#: Fewest profile rows in the band and under it to look for a rim.
RIM_MIN_ROWS = 5
#: The crest falls again before the top edge by at least this share of ``rim_min_mm``.
RIM_CREST_FALL = 0.25
#: A rim band shallower than this (mm) is no rim.
RIM_MIN_DEPTH_MM = 1.0
#: The lid inside a rim is at least this share of the wall's radius.
RIM_MIN_LID_SHARE = 0.2


def top_rim(F: Profile, S: Profile | None, cfg: MeasureConfig) -> dict[str, float] | None:
    """A rolled rim round the top of a rotational product (a can's double seam): a band at the
    top whose radius stands out from the wall below it by at least ``rim_min_mm`` and falls
    again at the very top (the rim's rounded crest). The silhouettes cannot see inside the
    rim; a rim stands round a lid recessed into it, modeled as deep as the rim band is tall
    (where the end panel meets the seam's inner wall). None where the top has no rim."""
    r = F.half.copy()
    if S is not None:
        r = 0.5 * (r + S.at(F.z))
    z = F.z - F.z_bottom
    H = F.height
    band_max = min(cfg.rim_max_mm, RIM_BAND_SHARE * H)
    below = (z > H - RIM_WALL_BANDS * band_max) & (z < H - band_max)
    top = z > H - band_max
    if below.sum() < RIM_MIN_ROWS or top.sum() < RIM_MIN_ROWS:
        return None
    wall = float(np.median(r[below]))
    rt, zt = r[top], z[top]
    k = int(np.argmax(rt))
    crest = float(rt[k])
    if crest - wall < cfg.rim_min_mm:
        return None
    # the crest must fall again before the top edge (a flared or widening top does not)
    end = rt[zt > zt[k]]
    if end.size < 2 or crest - float(np.min(end[:-1])) < RIM_CREST_FALL * cfg.rim_min_mm:
        return None
    out = np.flatnonzero(r[:np.flatnonzero(top)[0] + k] <= wall + 0.5 * (crest - wall))
    z0 = float(z[out[-1]]) if out.size else H - band_max
    depth = H - z0
    if depth < RIM_MIN_DEPTH_MM or depth >= band_max:
        return None
    inner = wall - (crest - wall)
    if inner <= RIM_MIN_LID_SHARE * wall:
        return None
    return {"wall_radius_mm": wall, "crest_radius_mm": crest, "inner_radius_mm": inner, "depth_mm": depth}


def recessed_lid(profile: np.ndarray, rim: dict[str, float]) -> np.ndarray:
    """The revolve profile with its top end turned into a lid recessed inside ``rim``: from the
    top edge in to the rim's inner radius, down by the rim's depth, then the lid to the axis."""
    p = np.asarray(profile, float)
    H = float(p[-1, 1])
    ri = rim["inner_radius_mm"]
    # the top rows of the silhouette close in over the rim's crest: the profile ends at the
    # last point outside the lid's radius, taken up to the top edge
    k = np.flatnonzero(p[:, 0] > ri + 0.1)
    if ri <= 0.2 or k.size == 0 or H - rim["depth_mm"] <= p[0, 1]:
        return p
    p = p[: k[-1] + 1]
    if p[-1, 1] < H - 1e-6:
        p = np.vstack([p, [[p[-1, 0], H]]])
    return np.vstack([p, [[ri, H], [ri, H - rim["depth_mm"]]]])
