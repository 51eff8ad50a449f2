"""The classes of the three cascade stages (paper, section 3.3).

stage ``catalogable``: not catalogable (0) / catalogable (1), from the front and side views
    and the PCA symmetry measures;
stage ``first_level``: macro family and first-level features, the code's first four digits
    (``0401`` ...), from the top and bottom views (with the front and side views);
stage ``second_level``: the last two digits (apical part), from the side and front views;
    only the codes the catalog holds under the chosen first level are candidates.
"""
from __future__ import annotations

from functools import lru_cache

NOT_CATALOGABLE = "not_catalogable"
CATALOGABLE = "catalogable"
STAGES = ("catalogable", "first_level", "second_level")

#: the views each stage's network sees, in channel order
STAGE_VIEWS: dict[str, tuple[str, ...]] = {
    "catalogable": ("front", "right"),
    "first_level": ("top", "bottom", "front", "right"),
    "second_level": ("right", "front"),
}


@lru_cache(maxsize=1)
def all_codes() -> tuple[str, ...]:
    # the catalog (and its geometry libraries) loads only where the label lists are asked for
    # (training): the cascade at inference reads its codes from its manifest
    import catalog

    return tuple(a.code for a in catalog.archetypes())


@lru_cache(maxsize=1)
def first_levels() -> tuple[str, ...]:
    return tuple(sorted({c[:4] for c in all_codes()}))


@lru_cache(maxsize=1)
def second_levels() -> tuple[str, ...]:
    return tuple(sorted({c[4:] for c in all_codes()}))


def stage_classes(stage: str) -> tuple[str, ...]:
    if stage == "catalogable":
        return (NOT_CATALOGABLE, CATALOGABLE)
    if stage == "first_level":
        return first_levels()
    if stage == "second_level":
        return second_levels()
    raise KeyError(f"unknown classifier stage '{stage}', expected one of {', '.join(STAGES)}")

