"""A visual hull's roof over a flat top: where no camera looks along the top, the reconstruction
closes over it in a tent that narrows to a ridge. `roof_start` finds the rim of the flat top under
it and `profile_below` cuts a profile there, for the archetypes whose topmost face is flat
(`flat_topped`)."""
from __future__ import annotations

import numpy as np

from pipeline.measure.silhouette import Profile


#: A hull's roof over a flat top narrows by more than this many mm of half-size per mm of height
#: (no catalog wall is flatter than about 1.6).
ROOF_SLOPE = 3.0
ROOF_RIM_MM = 0.3  # a row this much narrower than the rows 1-2 mm under it is still roof


FLAT_TOPMOST = ("shoulder, neck and cap", "tapered lid")
"""Second levels other than "flat top..." whose topmost face is flat too (a cap's top, a tapered
lid's top), under which a hull's roof stands as well. Not a dome or an arched lid (round all the way
up), nor a cone (its wall can be steeper than `ROOF_SLOPE`), a tube's crimp or a pouch's seal."""


def flat_topped(arch) -> bool:
    """Archetypes whose topmost face is flat (the catalog's second level says "flat top", or a cap
    or a tapered lid ends them)."""
    return arch.second_level.startswith("flat top") or arch.second_level in FLAT_TOPMOST


def roof_start(P: Profile) -> float:
    """Height of the rim of a flat top under a hull's roof: walking down from the top row while
    the half-size grows faster than `ROOF_SLOPE` over the millimetre below; the top edge where
    there is no roof. A roof lower than a millimetre counts too (its rows are a fraction of the
    width under them, and a residual on them would favour an archetype with a rounded top)."""
    z, h = P.z, P.half
    k = max(1, int(round(1.0 / P.mm_per_px)))
    i = len(z) - 1
    while i - k >= 0 and (h[i - k] - h[i]) > ROOF_SLOPE * max(z[i] - z[i - k], 1e-9):
        i -= 1
    if i == len(z) - 1:  # the top row is as wide as the rows under it: no roof
        return P.z_top
    # the roof's foot widens more slowly than ROOF_SLOPE over the millimetre below it: on down
    # to the first row as wide as the rows under it (the rim)
    while i - 2 * k >= 0 and h[i] < np.median(h[i - 2 * k:i - k + 1]) - max(ROOF_RIM_MM, 0.02 * h[i]):
        i -= 1
    return float(z[i] + P.mm_per_px / 2)


def profile_below(P: Profile, zr: float) -> Profile:
    """The profile's rows up to height ``zr``, its top at ``zr``."""
    import dataclasses

    keep = P.z <= zr
    return dataclasses.replace(P, z=P.z[keep], half=P.half[keep], raw_half=P.raw_half[keep], centre=P.centre[keep],
                               left=P.left[keep], right=P.right[keep], z_top=float(zr),
                               rows=P.rows[keep] if len(P.rows) == len(P.z) else P.rows)
