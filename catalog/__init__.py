"""The archetype catalog: codes, parameter schemas, parametric builders and exports.

    >>> import catalog
    >>> a = catalog.get("050102")
    >>> model = catalog.build("050102", a.defaults())
    >>> model.mesh            # watertight trimesh, mm, product frame
    >>> model.export("out/")  # model.step, model.glb, model.obj, model.stl, params.json

Codes are six digits in three pairs (paper, section 3.1): macro family (01 envelope, 02 box,
03 tube, 04 linear bottle, 05 curved bottle), first-level features (how many closed profiles
stand along the vertical axis and how they connect), second-level features (the apical part).
cadquery is imported only when a CAD solid is needed (`Model.solid`, STEP export).
"""
from __future__ import annotations

import difflib
from typing import Mapping, Sequence

import numpy as np

from catalog.archetype import FAMILIES, ROTATIONAL_FAMILIES, Archetype
from catalog.errors import BuildError, CatalogError, ParameterError, UnknownArchetype
from catalog.params import Bound, Param, ParamSchema, View

__all__ = [
    "FAMILIES", "ROTATIONAL_FAMILIES", "Archetype", "Param", "ParamSchema", "View", "Bound",
    "CatalogError", "UnknownArchetype", "ParameterError", "BuildError",
    "archetypes", "codes", "get", "build", "revolve", "nearest_codes",
]

_REGISTRY: dict[str, Archetype] | None = None


def _registry() -> dict[str, Archetype]:
    global _REGISTRY
    if _REGISTRY is None:
        from catalog.families import bottles, boxes, envelopes, tubes

        reg: dict[str, Archetype] = {}
        for mod in (envelopes, boxes, tubes, bottles):
            for a in mod.ARCHETYPES:
                if a.code in reg:
                    raise CatalogError(f"archetype code {a.code} is declared twice")
                reg[a.code] = a
        _REGISTRY = dict(sorted(reg.items()))
    return _REGISTRY


def archetypes(family: str | None = None) -> list[Archetype]:
    """Every archetype, ordered by code (optionally one macro family, e.g. '05')."""
    return [a for a in _registry().values() if family is None or a.family == family]


def codes() -> list[str]:
    return list(_registry())


def nearest_codes(code: str, n: int = 3) -> list[str]:
    """Valid codes closest to `code`: same family and first level first, then by spelling."""
    all_codes = codes()
    code = str(code)
    scored = sorted(
        all_codes,
        key=lambda c: (
            -sum(1 for i in range(0, 6, 2) if c[i : i + 2] == code[i : i + 2] and all(c[j : j + 2] == code[j : j + 2] for j in range(0, i, 2))),
            -difflib.SequenceMatcher(None, c, code).ratio(),
            c,
        ),
    )
    return scored[:n]


def get(code: str) -> Archetype:
    """The archetype with this six-digit code; UnknownArchetype names the nearest valid codes."""
    code = str(code).strip()
    try:
        return _registry()[code]
    except KeyError:
        pass
    what = "not a six-digit code" if not (len(code) == 6 and code.isdigit()) else "not in the catalog"
    near = nearest_codes(code)
    raise UnknownArchetype(f"unknown archetype code '{code}' ({what}); nearest valid codes: {', '.join(near)}")


def build(code: str, params: Mapping[str, float] | None = None, rotational: bool = False):
    """Build archetype `code` from a full parameter set (None: its defaults)."""
    return get(code).build(params, rotational=rotational)


def revolve(profile: Sequence[Sequence[float]] | np.ndarray, smooth: Sequence[bool] | None = None):
    """A model revolved from a measured (radius, z) profile, bottom to top, mm (paper,
    section 3.4: rotational products are modeled from their silhouette points directly)."""
    from catalog.model import Model
    from catalog.shape import Revolved

    shape = Revolved(np.asarray(profile, dtype=float), list(smooth) if smooth is not None else None)
    p = shape.profile
    params = {"profile_points": int(len(p)), "height": float(p[-1, 1] - p[0, 1]), "max_diameter": float(2 * p[:, 0].max())}
    return Model(None, params, rotational=True, shape=shape)
