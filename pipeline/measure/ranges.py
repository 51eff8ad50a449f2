"""Measured parameters against their archetype's catalog ranges and constraints: `check_ranges`
(the measurement's ``in_range`` records, the candidate choice's `pipeline.measure.choice.out_of_range`)."""
from __future__ import annotations


def check_ranges(arch, params: dict[str, float]) -> dict[str, str]:
    """Parameter -> why it violates its range or constraint (none: in range)."""
    out = {}
    for p in arch.params:
        v = params[p.name]
        if v < p.min or v > p.max:
            out[p.name] = f"{p.name} = {v:.3f} {p.unit} is out of its range [{p.min:g}, {p.max:g}] {p.unit}"
    for p in arch.params:
        if p.name in out:
            continue
        v = params[p.name]
        try:
            if p.lo is not None and v < p.lo.fn(params) - 1e-6:
                out[p.name] = f"{p.name} = {v:.3f} {p.unit} breaks its constraint: {p.lo.text} (>= {p.lo.fn(params):.3f})"
            elif p.hi is not None and v > p.hi.fn(params) + 1e-6:
                out[p.name] = f"{p.name} = {v:.3f} {p.unit} breaks its constraint: {p.hi.text} (<= {p.hi.fn(params):.3f})"
        except KeyError:
            pass
    return out
