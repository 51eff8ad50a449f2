"""Parameter schemas: what an archetype's dimensions are, their ranges, and which view measures them."""
from __future__ import annotations

import difflib
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field
from enum import Enum
from typing import Callable, Iterator, Mapping, Optional, Sequence

import numpy as np

from catalog.errors import ParameterError


class Infeasible(ParameterError):
    """Random draws so far leave no valid value for a later parameter."""

    def __init__(self, name: str, lo: float, hi: float):
        super().__init__(f"no valid value for '{name}': bounds [{lo:.6g}, {hi:.6g}]")


class View(str, Enum):
    """The orthographic view a parameter is measured in (paper, section 3.4)."""

    FRONT = "front"  # X sizes and Z positions
    SIDE = "side"    # Y sizes
    TOP = "top"      # section shape (corner radius, squareness)


@dataclass(frozen=True)
class Bound:
    """A bound that depends on other parameters: `fn(params) -> mm`, with a description for messages."""

    fn: Callable[[Mapping[str, float]], float]
    text: str


@dataclass(frozen=True)
class Param:
    """One dimension of an archetype.

    `min`/`max` are the static range; `lo`/`hi` are bounds that depend on parameters declared
    before this one (used both to validate and to sample valid random sets).
    """

    name: str
    min: float
    max: float
    default: float
    view: View
    doc: str = ""
    unit: str = "mm"
    lo: Optional[Bound] = None
    hi: Optional[Bound] = None

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "unit": self.unit,
            "min": self.min,
            "max": self.max,
            "default": self.default,
            "view": self.view.value,
            "doc": self.doc,
            "constraints": [b.text for b in (self.lo, self.hi) if b is not None],
        }


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def is_size(p: "Param") -> bool:
    """Whether a parameter is a length (mm): its range is the catalog's envelope of product
    sizes, not a condition of the shape."""
    return p.unit == "mm"


# Random sampling draws products whose features are visible: a sampling predicate
# (`ParamSchema.accept`) asks every feature that tells an archetype from its neighbours in the
# catalog (a slope change between profiles, a taper, a bend, a dome, a rounded edge) to move
# the outline by at least this much (mm, or this share of the product's largest size when
# that is more). Validation of given parameters does not use it.
MIN_VISIBLE_MM = 3.0
MIN_VISIBLE_SHARE = 0.02


_VISIBLE_SCALE: ContextVar[float] = ContextVar("visible_scale", default=1.0)


def visible_mm(largest_mm: float) -> float:
    """Least size of a distinguishing feature of a randomly sampled product whose largest
    size is `largest_mm`: max(MIN_VISIBLE_MM, MIN_VISIBLE_SHARE x largest_mm), times the
    scale of an enclosing `visibility_scale` (1 outside one)."""
    return _VISIBLE_SCALE.get() * max(MIN_VISIBLE_MM, MIN_VISIBLE_SHARE * float(largest_mm))


@contextmanager
def visibility_scale(scale: float) -> Iterator[None]:
    """Within the block, the sampling predicates ask features to be `scale` times the visible
    size (`visible_mm`): a measured product is judged with a margin below the size random
    products are drawn with (its parameters carry measurement error)."""
    if not (0.0 <= scale <= 10.0):
        raise ParameterError(f"visibility scale must be within [0, 10], got {scale}")
    token = _VISIBLE_SCALE.set(float(scale))
    try:
        yield
    finally:
        _VISIBLE_SCALE.reset(token)


@dataclass(frozen=True)
class Accept:
    """A sampling predicate: `fn(params) -> bool`, with a description for docs and messages."""

    fn: Callable[[Mapping[str, float]], bool]
    text: str


@dataclass(frozen=True)
class ParamSchema:
    """An ordered list of parameters: validation, defaults and random sampling.

    `accept` (optional) is the sampling predicate: `sample` draws again until it holds, so
    that random products show the features of their archetype (it never rejects parameters
    given to `validate`)."""

    params: Sequence[Param] = field(default_factory=tuple)
    accept: Optional[Accept] = None

    def names(self) -> list[str]:
        return [p.name for p in self.params]

    def defaults(self) -> dict[str, float]:
        return {p.name: float(p.default) for p in self.params}

    def __getitem__(self, name: str) -> Param:
        for p in self.params:
            if p.name == name:
                return p
        raise KeyError(name)

    def validate(self, values: Mapping[str, float], code: str = "", free_sizes: bool = False) -> dict[str, float]:
        """Check `values` against the schema; return them as floats in declaration order.

        With `free_sizes`, lengths (unit mm) may lie outside their static ranges (a product
        larger or smaller than the catalog foresees, as measured); the constraints between
        parameters, and the ranges of the other parameters, still hold.

        Raises ParameterError naming the parameter, its value and its range (or the constraint).
        """
        where = f" of archetype {code}" if code else ""
        names = self.names()
        unknown = [k for k in values if k not in names]
        if unknown:
            k = unknown[0]
            near = difflib.get_close_matches(k, names, n=3)
            hint = f"; did you mean {', '.join(near)}?" if near else f"; parameters are {', '.join(names)}"
            raise ParameterError(f"unknown parameter '{k}'{where}{hint}")
        missing = [n for n in names if n not in values]
        if missing:
            raise ParameterError(
                f"missing parameter{'s' if len(missing) > 1 else ''} {', '.join(repr(m) for m in missing)}{where}"
            )
        out: dict[str, float] = {}
        for p in self.params:
            raw = values[p.name]
            try:
                v = float(raw)
            except (TypeError, ValueError):
                raise ParameterError(f"parameter '{p.name}'{where} must be a number in {p.unit}, got {raw!r}") from None
            if not np.isfinite(v):
                raise ParameterError(f"parameter '{p.name}'{where} must be finite, got {raw!r}")
            if (v < p.min or v > p.max) and not (free_sizes and is_size(p) and v > 0):
                raise ParameterError(
                    f"parameter '{p.name}' = {_fmt(v)} {p.unit}{where} is out of its range "
                    f"[{_fmt(p.min)}, {_fmt(p.max)}] {p.unit}"
                )
            out[p.name] = v
        for p in self.params:
            v = out[p.name]
            if p.lo is not None:
                lo = p.lo.fn(out)
                if v < lo - 1e-9:
                    raise ParameterError(
                        f"parameter '{p.name}' = {_fmt(v)} {p.unit}{where} must be at least {_fmt(lo)} {p.unit} ({p.lo.text})"
                    )
            if p.hi is not None:
                hi = p.hi.fn(out)
                if v > hi + 1e-9:
                    raise ParameterError(
                        f"parameter '{p.name}' = {_fmt(v)} {p.unit}{where} must be at most {_fmt(hi)} {p.unit} ({p.hi.text})"
                    )
        return out

    def accepts(self, values: Mapping[str, float]) -> bool:
        """Whether a parameter set passes the sampling predicate (True without one)."""
        return self.accept is None or bool(self.accept.fn(values))

    def sample(self, rng: np.random.Generator, tries: int = 1000, accept_tries: int = 2000) -> dict[str, float]:
        """A random valid parameter set: each parameter uniform within its static range
        intersected with its dependent bounds, drawn in declaration order (drawn again when
        early draws leave a later parameter no room), and drawn again until the sampling
        predicate `accept` holds (at most `accept_tries` sets)."""
        for _ in range(accept_tries):
            values = self._sample_valid(rng, tries)
            if self.accepts(values):
                return values
        raise ParameterError(f"no random parameter set in {accept_tries} draws passes the sampling predicate "
                             f"({self.accept.text if self.accept else ''})")

    def _sample_valid(self, rng: np.random.Generator, tries: int) -> dict[str, float]:
        for _ in range(tries - 1):
            try:
                return self._sample_once(rng)
            except Infeasible:
                continue
        return self._sample_once(rng)

    def _sample_once(self, rng: np.random.Generator) -> dict[str, float]:
        out: dict[str, float] = {}
        for p in self.params:
            lo, hi = p.min, p.max
            if p.lo is not None:
                lo = max(lo, p.lo.fn(out))
            if p.hi is not None:
                hi = min(hi, p.hi.fn(out))
            if hi < lo:  # earlier draws left no room: the caller draws again
                raise Infeasible(p.name, lo, hi)
            out[p.name] = round(float(rng.uniform(lo, hi)), 3)
            out[p.name] = min(max(out[p.name], lo), hi)
        return out
