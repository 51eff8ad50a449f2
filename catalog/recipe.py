"""How the measure stage reads an archetype on its orthographic views, declared with the archetype.

The catalog says what an archetype is (its parameters, and through each parameter's ``view`` where
it shows); its `MeasureRecipe` says how its first values are read off the half-profiles and which
of the refinement's retries apply. The readers themselves are the measure stage's
(``pipeline.measure.families.READERS``): an archetype names one and gives its settings, so a new
archetype that reads like an existing one is declared in one place, its family's module.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Optional

#: The readers of first values the measure stage has (``pipeline.measure.families.READERS``).
READER_NAMES = ("envelope", "box", "lidded_box", "bulged_box", "tube", "bottle")
#: How a body's profile stations are joined: one smooth (PCHIP) loft, or straight (ruled) walls.
STATION_KINDS = ("smooth", "linear")


@dataclass(frozen=True)
class MeasureRecipe:
    """reader : which reader of first values measures it (one of `READER_NAMES`).
    step_px : slope step of the derivative analysis, pixels (paper: 5 to 10 px, by the complexity
        of the shape).
    options : the reader's settings (e.g. a pouch's ``standup``, a lid's kind, a bottle's profile
        count and apical part).
    stations : how the body's profile stations (``z_k``) are joined, where it has them: "smooth"
        or "linear"; None without stations. Sets how the refinement retries their placement.
    apical : the apical part's height parameter, placed together with the stations when a
        bottle still fits poorly; None where there is none.
    low_lid : its own top can narrow as steeply as a visual hull's roof over a flat top (a tapered
        lid a few mm deep): where cutting that narrowing leaves it out of range, it is measured
        uncut too.
    held_bands : thin bands (a pouch's seal) that a visual hull hides: fitted out of their
        ranges, they are held at the nearest end and the rest fitted again.
    rim : a rim proud round the top of a round product is modelled as a recessed lid.
    """

    reader: str
    step_px: int
    options: Mapping[str, Any] = field(default_factory=dict, hash=False)
    stations: Optional[str] = None
    apical: Optional[str] = None
    low_lid: bool = False
    held_bands: tuple[str, ...] = ()
    rim: bool = False

    def __post_init__(self) -> None:
        if self.reader not in READER_NAMES:
            raise ValueError(f"measure recipe: reader {self.reader!r} is not one of {', '.join(READER_NAMES)}")
        if self.stations is not None and self.stations not in STATION_KINDS:
            raise ValueError(f"measure recipe: stations {self.stations!r} is not one of {', '.join(STATION_KINDS)}")
        if not 1 <= int(self.step_px) <= 50:
            raise ValueError(f"measure recipe: step_px {self.step_px!r} is not a slope step of 1 to 50 pixels")
