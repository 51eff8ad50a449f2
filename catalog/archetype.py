"""An archetype: a six-digit code, its parameter schema and its builder (paper, section 3.1)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping, Optional

import numpy as np

from catalog.errors import ParameterError
from catalog.params import Param, ParamSchema
from catalog.recipe import MeasureRecipe

FAMILIES = {
    "01": "envelope",
    "02": "box",
    "03": "tube",
    "04": "linear bottle",
    "05": "curved bottle",
}
# Families whose products may have rotational development (circular sections).
ROTATIONAL_FAMILIES = ("04", "05")


@dataclass(frozen=True)
class Archetype:
    """One archetype of the catalog.

    code : six digits, three pairs: macro family, first-level features (closed profiles along
        the vertical axis and how they connect), second-level features (the apical part).
    make : params (validated, mm) -> shape (Stack, Revolved or ExtrudedProfile).
    overall : params -> (width X, depth Y, height Z) of the product, mm.
    circular : params -> the same params with circular sections (rotational development);
        None where the family has none.
    recipe : how the measure stage reads it on its views (`catalog.recipe.MeasureRecipe`).
    """

    code: str
    name: str
    description: str
    schema: ParamSchema
    make: Callable[[Mapping[str, float]], object]
    overall: Callable[[Mapping[str, float]], tuple[float, float, float]]
    first_level: str = ""
    second_level: str = ""
    circular: Optional[Callable[[dict], dict]] = None
    recipe: Optional[MeasureRecipe] = None

    @property
    def family(self) -> str:
        return self.code[:2]

    @property
    def family_name(self) -> str:
        return FAMILIES[self.family]

    @property
    def params(self) -> tuple[Param, ...]:
        return tuple(self.schema.params)

    @property
    def can_rotate(self) -> bool:
        return self.circular is not None

    def defaults(self) -> dict[str, float]:
        return self.schema.defaults()

    def validate(self, params: Mapping[str, float] | None = None, rotational: bool = False,
                 free_sizes: bool = False) -> dict[str, float]:
        """Defaults filled in for what `params` leaves out is NOT done here: every parameter
        must be given (use `resolve` to start from the defaults). `free_sizes`: see
        `ParamSchema.validate`."""
        values = dict(params or {})
        if rotational:
            if self.circular is None:
                raise ParameterError(
                    f"archetype {self.code} ({self.name}) has no rotational development; "
                    f"only families {', '.join(ROTATIONAL_FAMILIES)} do"
                )
            values = self.circular(values)
        return self.schema.validate(values, self.code, free_sizes)

    def resolve(self, overrides: Mapping[str, float] | None = None, rotational: bool = False) -> dict[str, float]:
        """The defaults with `overrides` applied, validated."""
        values = self.defaults()
        for k in overrides or {}:
            if k not in values:
                self.schema.validate({**values, k: overrides[k]}, self.code)  # raises, naming it
        values.update(overrides or {})
        return self.validate(values, rotational)

    def sample(self, rng: np.random.Generator, rotational: bool = False, tries: int = 2000) -> dict[str, float]:
        """A random valid parameter set (uniform in the ranges that the constraints leave)
        that passes the schema's sampling predicate (`ParamSchema.accept`: the archetype's
        distinguishing features are visible); with `rotational`, the predicate must also hold
        for the circular sections."""
        for _ in range(tries):
            values = self.schema.sample(rng)
            if not rotational:
                return values
            values = self.validate(values, rotational=True)
            if self.schema.accepts(values):
                return values
        raise ParameterError(f"archetype {self.code}: no random rotational parameter set in {tries} draws passes "
                             f"the sampling predicate")

    def build(self, params: Mapping[str, float] | None = None, rotational: bool = False, free_sizes: bool = False):
        """Build the model from a full parameter set (None: the defaults); `free_sizes`: lengths
        outside their ranges are built as given (`ParamSchema.validate`)."""
        from catalog.model import Model

        values = self.resolve(None, rotational) if params is None else self.validate(params, rotational, free_sizes)
        return Model(self, values, rotational=rotational)

    def as_dict(self) -> dict:
        w, d, h = self.overall(self.defaults())
        return {
            "code": self.code,
            "family": self.family,
            "family_name": self.family_name,
            "name": self.name,
            "description": self.description,
            "first_level": self.first_level,
            "second_level": self.second_level,
            "rotational_development": self.can_rotate,
            "overall_at_defaults_mm": [round(w, 3), round(d, 3), round(h, 3)],
            "parameters": [p.as_dict() for p in self.params],
        }
