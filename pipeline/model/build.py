"""The archetype builder: a catalog model from a measurements document (paper, section 3.5).

Rotational products are revolved from their measured (radius, z) profile (`catalog.revolve`);
the others are built by their archetype's builder. A length outside its catalog range is built
as measured; any other parameter outside its range or a constraint (or every one, where the
builder cannot make the measured sizes) is brought to the nearest valid value. Each such change
comes back as a warning. `model_with_fallbacks` tries the measure stage's other candidates in
turn when the measured archetype does not build.
"""
from __future__ import annotations

from typing import Any

import numpy as np

import catalog
from catalog.params import is_size
from pipeline.model.errors import ModelError


def _nearest_valid(arch, params: dict[str, float], free_sizes: bool = False) -> tuple[dict[str, float], list[str]]:
    """Parameters brought into their ranges and constraints (in declaration order), and what
    changed. With ``free_sizes``, a length outside its range alone is kept as measured (noted):
    the catalog's size range is not a condition of the shape, and a model at the range's end
    would be the wrong size."""
    out = dict(params)
    notes = []
    for p in arch.params:
        v = out[p.name]
        free = free_sizes and is_size(p) and v > 0
        lo, hi = (0.0, np.inf) if free else (p.min, p.max)
        if p.lo is not None:
            lo = max(lo, p.lo.fn(out))
        if p.hi is not None:
            hi = min(hi, p.hi.fn(out))
        w = min(max(v, lo), hi) if lo <= hi else lo
        if abs(w - v) > 1e-9:
            notes.append(f"{p.name} = {v:.3f} {p.unit} is outside [{lo:.3f}, {hi:.3f}] {p.unit}: built with {w:.3f}")
            out[p.name] = w
        elif free and not (p.min <= v <= p.max):
            notes.append(f"{p.name} = {v:.3f} {p.unit} is outside its catalog range [{p.min:g}, {p.max:g}] {p.unit}: built as measured")
    return out, notes


def model_from_measurements(doc: dict[str, Any], solid: bool = True):
    """(catalog Model, warnings) from a measurements document (measure stage).

    A rotational product is revolved from its measured profile; where the CAD kernel cannot
    revolve that profile (a figurine's outline can cross itself), the archetype is built from
    its measured parameters instead, as a product that is not rotational would be. The
    parameters are built as measured, or brought to the nearest valid values where the builder
    cannot make them. With ``solid`` each build must also give the CAD kernel's solid (the STEP
    export needs it). Raises ModelError when none of these builds."""
    code = doc["archetype"]
    notes: list[str] = []
    if doc.get("rotational") and doc.get("profile"):
        prof = np.asarray(doc["profile"], float)
        try:
            model = catalog.revolve(prof)
            _check_model(model, solid)
            return model, []
        except (catalog.CatalogError, ModelError) as exc:
            notes.append(f"the measured profile cannot be revolved ({exc}): built from archetype {code}'s parameters")
    arch = catalog.get(code)
    measured = {k: float(v) for k, v in doc["parameters"].items()}
    bad = sorted(k for k, v in measured.items() if not np.isfinite(v))
    if bad:
        raise ModelError(f"archetype {code} cannot be built: the measurement gave no value for {', '.join(bad)}")
    rotational = bool(doc.get("rotational"))
    params, size_notes = _nearest_valid(arch, measured, free_sizes=True)
    try:
        model = arch.build(params, rotational=rotational, free_sizes=True)
        _check_model(model, solid)
        failure = None
    except (catalog.CatalogError, ModelError) as exc:  # at the measured sizes: fall back to the ranges
        model, failure = None, str(exc)
    clamped, clamp_notes = _nearest_valid(arch, measured)
    if model is not None:
        return model, notes + size_notes
    notes += clamp_notes + [f"built within the catalog's ranges: at the measured sizes {failure}"]
    try:
        model = arch.build(clamped, rotational=rotational)
        _check_model(model, solid)
    except (catalog.CatalogError, ModelError) as exc:
        raise ModelError(f"archetype {code} cannot be built from the measured parameters, nor from the nearest "
                         f"valid ones: {exc}") from exc
    return model, notes


def _check_model(model, solid: bool = True) -> None:
    """Raise ModelError unless the model's mesh is a closed solid (and, with ``solid``, the CAD
    kernel makes its solid: the STEP export needs it)."""
    mesh = model.mesh
    if not (mesh.is_watertight and mesh.volume > 0):
        raise ModelError("the model's mesh is not a closed solid")
    if solid:
        try:
            model.solid
        except catalog.CatalogError as exc:
            raise ModelError(f"the CAD kernel cannot make the solid: {exc}") from exc
        except Exception as exc:  # noqa: BLE001 - OCC's own failures (StdFail_NotDone, ...) carry no common base
            raise ModelError(f"the CAD kernel cannot make the solid: {type(exc).__name__}: {exc}") from exc


def model_with_fallbacks(doc: dict[str, Any], others: list[dict[str, Any]] = (), solid: bool = True) -> tuple[Any, list[str], dict[str, Any]]:
    """(model, warnings, the measurements document it was built from): the measured archetype
    (`model_from_measurements`: its profile, its parameters, the nearest valid ones), else each
    of the other measured candidates ``others`` in turn (the measure stage's order). Raises
    ModelError naming every failure when nothing builds."""
    failures = []
    for i, d in enumerate([doc, *others]):
        try:
            model, notes = model_from_measurements(d, solid)
        except (ModelError, KeyError, ValueError) as exc:
            failures.append(f"{d.get('archetype')}: {exc}")
            continue
        if i:
            notes = [f"archetype {doc.get('archetype')} could not be built ({'; '.join(failures)}): built as the "
                     f"next candidate, {d['archetype']}"] + notes
        return model, notes, d
    raise ModelError("no model could be built: " + "; ".join(failures))
