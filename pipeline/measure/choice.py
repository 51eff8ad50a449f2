"""The calibrated choice among the classifier's candidate archetypes.

Each candidate that could be measured is described by `features` (the classifier's probability,
how well its model fits the front/side profiles and the top outline, which of its measured
parameters fall outside their ranges or constraints, whether its defining features show, how
complex it is, and whether it is the classifier's own first choice). A product's candidates are
scored by one weight vector, ``score = w . x``, and the highest score is kept: a conditional logit
whose probabilities ``softmax(score)`` over a product's candidates are calibrated on rig captures
(`benchmarks/measure_rig.py --fit-choice`, on the products of its own data seed: no training or
evaluation seed). The fitted weights ship in ``choice.json`` beside this file with the seed, the
number of products and the command that made them.

    from pipeline.measure.choice import load_choice
    model = load_choice()                 # None when choice.json is missing
    scores = model.scores(fits)           # one per candidate entry, None for one that failed
"""
from __future__ import annotations

import functools
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.measure.errors import ModelFileError

from pipeline.measure.ranges import check_ranges

CHOICE_PATH = Path(__file__).with_name("choice.json")

#: The features of one candidate, in the order of the weights.
FEATURES = ("log_p", "first", "log_profile_rms", "profile_rms", "log_top_rms", "top_rms",
            "shape_out_of_range", "size_out_of_range", "hides_features", "complexity")

#: Residuals are read on a log scale above this floor (mm): 0.02 and 0.2 mm are as far apart as
#: 0.2 and 2 mm, which a fit on hull views needs (the right archetype fits exact views to a few
#: hundredths of a millimetre and hull views to a few tenths).
LOG_FLOOR_MM = 0.03
#: Residuals are read on a linear scale up to this many mm (a model 5 or 50 mm off is as wrong).
CLIP_MM = 3.0
#: A probability counts as at least this much (the classifier's 0 is not a veto).
P_FLOOR = 1e-4


#: The parameters that size a product rather than shape it: its overall width, depth and height
#: and its sections' (a bottle's ``width_2``). Out of the catalog's range they are built as
#: measured (the catalog's envelope of sizes is no condition of the shape).
SIZE_NAME = re.compile(r"(width|depth|height)(_\d+)?$")


def out_of_range(code: str, params: dict[str, float]) -> tuple[int, int]:
    """(shape parameters, sizes) of archetype ``code`` measured outside their range or
    breaking a constraint. A size out of its catalog range is still built as measured; a shape
    parameter out of range (a seal 7 mm thick, a bottle's shoulder taller than its body) says
    the archetype does not describe the product."""
    import catalog

    arch = catalog.get(code)
    try:
        bad = check_ranges(arch, {p.name: float(params[p.name]) for p in arch.params})
    except KeyError:  # parameters of another archetype: all out
        return len(arch.params), 0
    sizes = {p.name for p in arch.params if SIZE_NAME.match(p.name)}
    return sum(1 for k in bad if k not in sizes), sum(1 for k in bad if k in sizes)


def features(fits: list[dict[str, Any]]) -> list[np.ndarray | None]:
    """The feature vector (`FEATURES`) of each candidate entry of one product
    (`pipeline.measure.measure_candidate`'s entries, the classifier's order); None for one that
    could not be measured. A candidate whose top outline could not be compared takes the worst
    top residual of the others (an outline that cannot be checked earns nothing)."""
    ok = [f for f in fits if "profile_rms_mm" in f and not f.get("error")]
    tops = [f["top_rms_mm"] for f in ok if f.get("top_rms_mm") is not None]
    worst_top = max(tops) if tops else 0.0
    first = fits[0].get("archetype") if fits else None
    out: list[np.ndarray | None] = []
    for f in fits:
        if f not in ok:
            out.append(None)
            continue
        prof = float(f["profile_rms_mm"])
        top = float(worst_top if f.get("top_rms_mm") is None else f["top_rms_mm"])
        if "shape_out_of_range" in f:
            shape_bad, size_bad = int(f["shape_out_of_range"]), int(f["size_out_of_range"])
        else:
            shape_bad, size_bad = out_of_range(f["archetype"], f.get("measured") or {})
        out.append(np.array([
            math.log(max(float(f.get("p", 0.0)), P_FLOOR)),
            1.0 if f.get("archetype") == first else 0.0,
            math.log(prof + LOG_FLOOR_MM), min(prof, CLIP_MM),
            math.log(top + LOG_FLOOR_MM), min(top, CLIP_MM),
            float(shape_bad), float(size_bad),
            1.0 if f.get("shows_features") is False else 0.0,
            float(f.get("parameters", 0)) / 10.0,
        ]))
    return out


@dataclass
class ChoiceModel:
    """Fitted weights of the candidate score, and where they came from."""

    weights: np.ndarray
    record: dict[str, Any] = field(default_factory=dict)

    def scores(self, fits: list[dict[str, Any]]) -> list[float | None]:
        return [None if x is None else float(self.weights @ x) for x in features(fits)]

    def upper_bound(self, p: float, first: bool, parameters: int) -> float:
        """The highest score a candidate not yet measured can reach: its probability, rank and
        parameter count are known; its fit at best is perfect (residuals 0, nothing out of range,
        its features shown), or whatever the weights prefer within the features' ranges."""
        w = dict(zip(FEATURES, self.weights))
        r = np.concatenate([np.linspace(0.0, 1.0, 201), np.linspace(1.0, 100.0, 200)])
        prof = float(np.max(w["log_profile_rms"] * np.log(r + LOG_FLOOR_MM) + w["profile_rms"] * np.minimum(r, CLIP_MM)))
        top = float(np.max(w["log_top_rms"] * np.log(r + LOG_FLOOR_MM) + w["top_rms"] * np.minimum(r, CLIP_MM)))
        if max(w["log_profile_rms"], w["log_top_rms"], w["shape_out_of_range"], w["size_out_of_range"]) > 0:
            return math.inf  # a worse fit would score higher without end: no bound
        return (w["log_p"] * math.log(max(p, P_FLOOR)) + w["first"] * float(first) + prof + top
                + max(0.0, w["hides_features"]) + w["complexity"] * parameters / 10.0)

    def probabilities(self, fits: list[dict[str, Any]]) -> list[float | None]:
        """The softmax of the scores over the candidates that were measured."""
        s = self.scores(fits)
        v = np.array([x for x in s if x is not None])
        if not v.size:
            return [None] * len(s)
        e = np.exp(v - v.max())
        e /= e.sum()
        it = iter(e)
        return [None if x is None else float(next(it)) for x in s]


def load_model_file(path: Path | str | None, default: Path, what: str, features: tuple[str, ...], build) -> Any:
    """A fitted model read from ``path`` (None or empty: ``default``) and made by
    ``build(doc, path)``, cached while the file is unchanged; None where the file is missing.
    A file that is not JSON, or whose ``features`` are not ``features``, raises ModelFileError
    naming it as not a ``what``."""
    path = Path(path) if path else default
    try:
        stamp = path.stat().st_mtime_ns
    except OSError:
        return None
    return _load_model_file(str(path), stamp, what, features, build)


@functools.lru_cache(maxsize=16)
def _load_model_file(path: str, stamp: int, what: str, features: tuple[str, ...], build) -> Any:
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise ModelFileError(f"{path}: not a {what} ({exc})") from None
    if not isinstance(doc, dict) or list(doc.get("features") or []) != list(features):
        raise ModelFileError(f"{path}: expected the features {list(features)}, got {doc.get('features') if isinstance(doc, dict) else doc!r}")
    return build(doc, path)


def load_choice(path: Path | str | None = None) -> ChoiceModel | None:
    """The shipped (``path`` None or empty) or given choice model; None where the file is
    missing. A file that is not a choice model raises ModelFileError naming it."""
    return load_model_file(path, CHOICE_PATH, "candidate-choice model", FEATURES, _choice_model)


def _choice_model(doc: dict[str, Any], path: str) -> ChoiceModel:
    w = np.asarray(doc.get("weights"), float)
    if w.shape != (len(FEATURES),) or not np.all(np.isfinite(w)):
        raise ModelFileError(f"{path}: expected {len(FEATURES)} finite weights")
    return ChoiceModel(w, doc)


#: Signs the fit keeps: a likelier candidate never scores lower, nor a better fit, nor one that
#: keeps within its ranges and shows its features (and so a candidate not yet measured has a best
#: possible score, `ChoiceModel.upper_bound`).
MONOTONE = {"log_p": (0.0, None), "log_profile_rms": (None, 0.0), "profile_rms": (None, 0.0), "log_top_rms": (None, 0.0),
            "top_rms": (None, 0.0), "shape_out_of_range": (None, 0.0), "size_out_of_range": (None, 0.0),
            "hides_features": (None, 0.0)}


def fit_choice(products: list[tuple[list[dict[str, Any]], str]], l2: float = 0.05) -> tuple[np.ndarray, dict[str, Any]]:
    """Weights of the conditional logit over each product's candidates (entries, true code),
    by maximum likelihood with an L2 penalty ``l2`` (per product) on the weights but the
    probability's. Products whose true code was not measured among their candidates cannot
    teach the choice and are left out. Returns (weights, figures of the fit)."""
    from scipy.optimize import minimize

    sets = []
    for fits, truth in products:
        xs = features(fits)
        idx = [i for i, x in enumerate(xs) if x is not None]
        right = [j for j, i in enumerate(idx) if fits[i].get("archetype") == truth]
        if len(idx) < 2 or not right:
            continue
        sets.append((np.stack([xs[i] for i in idx]), right[0]))
    if not sets:
        raise ValueError("no product has its true archetype among two or more measured candidates")
    n = len(sets)
    pen = np.full(len(FEATURES), l2)
    pen[0] = 0.0

    def nll(w):
        val, grad = 0.0, np.zeros_like(w)
        for X, y in sets:
            s = X @ w
            m = s.max()
            e = np.exp(s - m)
            z = e.sum()
            val += -(s[y] - m - math.log(z))
            grad += -(X[y] - (e / z) @ X)
        val += n * 0.5 * float(pen @ (w * w))
        grad += n * pen * w
        return val / n, grad / n

    w0 = np.zeros(len(FEATURES))
    w0[0] = 1.0
    res = minimize(nll, w0, jac=True, method="L-BFGS-B", bounds=[MONOTONE.get(f, (None, None)) for f in FEATURES])
    w = res.x
    right = sum(int(np.argmax(X @ w) == y) for X, y in sets)
    return w, {"products": n, "right": right, "mean_nll": round(float(res.fun), 4), "converged": bool(res.success)}
