"""The catalog's exception tree: `CatalogError` and its children."""
from __future__ import annotations


class CatalogError(Exception):
    """Base class of every error the catalog raises."""


class UnknownArchetype(CatalogError, KeyError):
    """An archetype code that the catalog does not hold."""

    def __str__(self) -> str:  # KeyError quotes its message otherwise
        return str(self.args[0]) if self.args else "unknown archetype"


class ParameterError(CatalogError, ValueError):
    """A parameter that is missing, unknown, out of its range or breaks a constraint."""


class BuildError(CatalogError):
    """The CAD kernel could not build a valid solid from a parameter set."""


class SubdError(CatalogError, ValueError):
    """A subdivision cage that Catmull-Clark cannot refine: a face of fewer than three vertices,
    an index out of range, an edge shared by more than two faces, a crease that is no edge."""
