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

from catalog.archetype import FAMILIES, ROTATIONAL_FAMILIES, Archetype
from catalog.errors import BuildError, CatalogError, ParameterError, UnknownArchetype
from catalog.measured import revolve
from catalog.params import Bound, Param, ParamSchema, View
from catalog.registry import archetypes, build, codes, get, nearest_codes

__all__ = [
    "FAMILIES", "ROTATIONAL_FAMILIES", "Archetype", "Param", "ParamSchema", "View", "Bound",
    "CatalogError", "UnknownArchetype", "ParameterError", "BuildError",
    "archetypes", "codes", "get", "build", "revolve", "nearest_codes",
]
