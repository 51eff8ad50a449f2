"""The catalog's registry: every archetype by its six-digit code, looked up, listed and built.

The registry is filled on first use from the family modules (`catalog.families`) and kept for
the life of the process.
"""
from __future__ import annotations

import difflib
from typing import Mapping

from catalog.archetype import Archetype
from catalog.errors import CatalogError, UnknownArchetype

_REGISTRY: dict[str, Archetype] | None = None


def _registry() -> dict[str, Archetype]:
    global _REGISTRY
    if _REGISTRY is None:
        # the family modules (and scipy, which the bottles need) load on the first lookup, not
        # on `import catalog`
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
