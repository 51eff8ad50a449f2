"""Models of rotational products revolved from a measured silhouette profile (paper, section
3.4), outside the coded archetypes."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from catalog.model import Model
from catalog.shape import Revolved


def revolve(profile: Sequence[Sequence[float]] | np.ndarray, smooth: Sequence[bool] | None = None):
    """A model revolved from a measured (radius, z) profile, bottom to top, mm (paper,
    section 3.4: rotational products are modeled from their silhouette points directly)."""
    shape = Revolved(np.asarray(profile, dtype=float), list(smooth) if smooth is not None else None)
    p = shape.profile
    params = {"profile_points": int(len(p)), "height": float(p[-1, 1] - p[0, 1]), "max_diameter": float(2 * p[:, 0].max())}
    return Model(None, params, rotational=True, shape=shape)
