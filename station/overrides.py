"""The operator's overrides of a job (``overrides.json`` in the job folder: archetype,
parameters, read by the measure and model stages and by the report) and which of its
parameters apply to the measurements (`applicable_overrides`). Re-exported by `station.stages`.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from station.stage_core import read_doc


def overrides(job_dir: Path) -> dict[str, Any]:
    """The operator's overrides of the job (``overrides.json``: archetype, parameters)."""
    return read_doc(Path(job_dir) / "overrides.json")


def applicable_overrides(job_dir: Path, doc: dict[str, Any]) -> tuple[dict[str, float], list[str]]:
    """The operator's parameters (``overrides.json``) that apply to the measurements ``doc``:
    (name -> value, what was left out and why). A parameter the measured archetype does not
    have (the overrides were given for another one) or a value that is not a finite number is
    left out, with a warning: the model is never built from it, and the job never fails on it."""
    given = overrides(job_dir).get("parameters") or {}
    known = doc.get("parameters") or {}
    code = doc.get("archetype")
    params: dict[str, float] = {}
    dropped: list[str] = []
    for k, v in (given.items() if isinstance(given, dict) else ()):
        if k not in known:
            dropped.append(f"the operator's {k} = {v!r} is not a parameter of archetype {code}: not applied")
        elif isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            dropped.append(f"the operator's {k} = {v!r} is not a finite number: not applied")
        else:
            params[k] = float(v)
    return params, dropped

