"""The calibrated review decision: how likely the model the station is about to build is wrong.

After the candidate choice, the product is described by `features` (how sure the choice is
among the measured candidates, the classifier's confidence in its first and second levels,
whether the choice overrode the classifier's first candidate, how well the chosen archetype
fits the profiles and the top outline, its parameters out of range, the largest uncertainty of
its measured sizes, and whether its defining features show). A logistic model gives the
probability that the model is of the wrong archetype and the product goes to review where it is at least the model's threshold.

The weights are fitted on rig captures of their own data seeds (`benchmarks/measure_rig.py
--fit-review`, never a training or evaluation seed) and ship in ``review.json`` beside this file
with the seeds, the counts, the threshold's calibration (set to send at least 90% of the calibration products' wrong models
to review, out of fold, and the share of them it then sends) and the command.

    from pipeline.measure.review import load_review, features
    model = load_review()                         # None when review.json is missing
    p = model.probability(features(fits, k, choice_p, confidence, measurements))
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.measure.errors import ModelFileError

from pipeline.measure.choice import LOG_FLOOR_MM, P_FLOOR, load_model_file
from pipeline.measure.config import MeasureConfig

REVIEW_PATH = Path(__file__).with_name("review.json")

#: The catalog's macro families, one feature each (the chosen archetype's): how often a model is
#: wrong differs by family (pouches and tubes on hull views more often than boxes).
FAMILIES = ("01", "02", "03", "04", "05")

#: The features of one product, in the order of the weights.
FEATURES = ("log_choice_p", "log_first_level", "log_second_level", "not_first", "log_p", "log_profile_rms",
            "log_top_rms", "profile_gap", "top_gap", "close_alternatives", "shape_out_of_range", "size_out_of_range",
            "log_uncertainty", "hides_features") + tuple(f"family_{f}" for f in FAMILIES)

#: Uncertainties are read on a log scale above this floor (mm).
UNCERTAINTY_FLOOR_MM = 0.1
#: An alternative candidate fits as well as the chosen one when its profile residual is at most
#: this much (mm) larger.
CLOSE_MM = 0.05
#: The residual gaps of a product measured as one candidate (no alternative at all).
NO_ALTERNATIVE_GAP = 3.0


def _log_mm(v: Any) -> float:
    return math.log((float(v) if isinstance(v, (int, float)) and math.isfinite(v) else 0.0) + LOG_FLOOR_MM)


def features(fits: list[dict[str, Any]], k: int, choice_p: float | None, confidence: dict[str, Any] | None,
             measurements: list[dict[str, Any]] | None) -> np.ndarray:
    """The feature vector (`FEATURES`) of a product whose measured candidate entries
    (`pipeline.measure.measure_candidate`'s, the classifier's order, so ``fits[0]`` is its first
    candidate) are ``fits`` and whose chosen one is ``fits[k]``; ``choice_p`` the choice's
    calibrated probability (None: one candidate, so 1), ``confidence`` the classifier's per-stage
    confidences and ``measurements`` the measurement document's parameter list (their
    ``uncertainty``). The gaps are how much worse (log residual) the best other measured
    candidate fits the profiles and the top outline."""
    conf = confidence or {}
    entry = fits[k]

    def _log_p(v: Any) -> float:
        return math.log(max(float(v), P_FLOOR)) if isinstance(v, (int, float)) and math.isfinite(v) else 0.0

    unc = [float(m["uncertainty"]) for m in measurements or []
           if m.get("unit") == "mm" and isinstance(m.get("uncertainty"), (int, float)) and math.isfinite(m["uncertainty"])]
    others = [f for i, f in enumerate(fits) if i != k and "profile_rms_mm" in f and not f.get("error")]
    prof, top = _log_mm(entry.get("profile_rms_mm")), _log_mm(entry.get("top_rms_mm"))
    gap = min((_log_mm(f["profile_rms_mm"]) for f in others), default=prof + NO_ALTERNATIVE_GAP) - prof
    top_gap = min((_log_mm(f.get("top_rms_mm")) for f in others), default=top + NO_ALTERNATIVE_GAP) - top
    close = sum(1 for f in others if float(f["profile_rms_mm"]) <= float(entry.get("profile_rms_mm", 0.0)) + CLOSE_MM)
    family = str(entry.get("archetype") or "")[:2]
    return np.array([
        _log_p(1.0 if choice_p is None else choice_p),
        _log_p(conf.get("first_level", 1.0)), _log_p(conf.get("second_level", 1.0)),
        1.0 if k != 0 else 0.0, _log_p(entry.get("p", 1.0)),
        prof, top, gap, top_gap, float(close),
        float(entry.get("shape_out_of_range", 0)), float(entry.get("size_out_of_range", 0)),
        math.log(max(unc, default=0.0) + UNCERTAINTY_FLOOR_MM),
        1.0 if entry.get("shows_features") is False else 0.0,
    ] + [1.0 if family == f else 0.0 for f in FAMILIES])


#: How a feature reads in a review reason, where it raised the probability the most.
WORDS = {"log_choice_p": "the choice among the candidate archetypes is unsure",
         "log_first_level": "the classifier is unsure of the first level",
         "log_second_level": "the classifier is unsure of the second level",
         "not_first": "the measurement kept another archetype than the classifier's first",
         "log_p": "the classifier gave the chosen archetype a low probability",
         "profile_gap": "another archetype fits the front and side silhouettes about as well",
         "top_gap": "another archetype fits the top outline about as well",
         "close_alternatives": "several archetypes fit about as well",
         "log_profile_rms": "the model fits the front and side silhouettes poorly",
         "log_top_rms": "the model fits the top outline poorly",
         "shape_out_of_range": "shape parameters fall outside the archetype's ranges",
         "size_out_of_range": "sizes fall outside the archetype's ranges",
         "log_uncertainty": "a size cannot be measured reliably from these views",
         "hides_features": "the archetype's defining features do not show",
         **{f"family_{f}": f"archetypes of family {f} are the hardest to tell apart on the rig's views" for f in FAMILIES}}


@dataclass
class ReviewModel:
    """Fitted logistic weights over standardised features, the threshold, and where they came from."""

    bias: float
    weights: np.ndarray
    mean: np.ndarray
    scale: np.ndarray
    threshold: float
    record: dict[str, Any] = field(default_factory=dict)

    def _z(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, float) - self.mean) / self.scale

    def probability(self, x: np.ndarray) -> float:
        """The probability that the model is wrong."""
        s = self.bias + float(self.weights @ self._z(x))
        return 1.0 / (1.0 + math.exp(-max(min(s, 50.0), -50.0)))

    def reasons(self, x: np.ndarray, most: int = 2) -> list[str]:
        """What raised the probability most for this product (against the calibration set's
        average product), in words."""
        c = self.weights * self._z(x)
        order = [i for i in np.argsort(-c) if c[i] > 0][:most]
        return [WORDS[FEATURES[i]] for i in order]


def load_review(path: Path | str | None = None) -> ReviewModel | None:
    """The shipped (``path`` None or empty) or given review model; None where the file is
    missing. A file that is not a review model raises ModelFileError naming it."""
    return load_model_file(path, REVIEW_PATH, "review model", FEATURES, _review_model)


def _review_model(doc: dict[str, Any], path: str) -> ReviewModel:
    arrays = {}
    for key in ("weights", "mean", "scale"):
        a = np.asarray(doc.get(key), float)
        if a.shape != (len(FEATURES),) or not np.all(np.isfinite(a)) or (key == "scale" and np.any(a <= 0)):
            raise ModelFileError(f"{path}: expected {len(FEATURES)} finite {key}" + (" above 0" if key == "scale" else ""))
        arrays[key] = a
    bias, thr = doc.get("bias"), doc.get("threshold")
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in (bias, thr)) or not 0.0 < thr < 1.0:
        raise ModelFileError(f"{path}: expected a finite bias and a threshold in (0, 1), got {bias!r} and {thr!r}")
    return ReviewModel(float(bias), arrays["weights"], arrays["mean"], arrays["scale"], float(thr), doc)


def calibrated_review(doc: dict[str, Any], fits: list[dict[str, Any]], k: int, choice_p: float | None,
                       confidence: dict[str, Any] | None, reviewer: ReviewModel, cfg: MeasureConfig, st: Any) -> None:
    """The measure stage's review of ``doc`` (the measurement of ``fits[k]``, the chosen
    candidate) decided by the calibrated model ``reviewer``: the product is sent where the
    probability of a wrong model is at least ``cfg.review_p`` (or the model's threshold); the
    rules' reasons stay in the document as ``rule_notes`` and, where the product is not sent,
    warnings. The probability goes into ``st.results["review_p"]``."""
    x = features(fits, k, choice_p, confidence, doc.get("measurements"))
    p = reviewer.probability(x)
    thr = cfg.review_p or reviewer.threshold
    notes = list(doc["review_reasons"])
    doc["rule_notes"] = notes
    doc["review_p"] = round(p, 4)
    st.results["review_p"] = round(p, 4)
    if p >= thr:
        doc["needs_review"] = True
        doc["review_reasons"] = [f"the model is likely wrong (calibrated probability {p:.2f}, review from {thr:.2f}): "
                                 + "; ".join(reviewer.reasons(x) or ["several small doubts together"])] + notes
    else:
        doc["needs_review"] = False
        doc["review_reasons"] = []
        doc["warnings"] += [f"{n} (not sent to review: calibrated probability of a wrong model {p:.2f}, under {thr:.2f})"
                            for n in notes]


def _logistic(Z: np.ndarray, y: np.ndarray, l2: float) -> tuple[np.ndarray, Any]:
    """(bias, weights...) of the L2-penalised logistic regression of ``y`` on the standardised ``Z``."""
    from scipy.optimize import minimize

    def nll(w):
        s = np.clip(Z @ w[1:] + w[0], -50, 50)
        p = 1.0 / (1.0 + np.exp(-s))
        val = -np.mean(y * np.log(p + 1e-12) + (1 - y) * np.log(1 - p + 1e-12)) + 0.5 * l2 * float(w[1:] @ w[1:])
        return val, np.r_[np.mean(p - y), Z.T @ (p - y) / len(y) + l2 * w[1:]]

    res = minimize(nll, np.zeros(Z.shape[1] + 1), jac=True, method="L-BFGS-B")
    return res.x, res


def _standardise(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean, scale = X.mean(0), X.std(0)
    return mean, np.where(scale > 1e-9, scale, 1.0)


def fit_review(X: np.ndarray, y: np.ndarray, l2: float = 0.2, recall: float = 0.9, folds: int = 5,
               seed: int = 0) -> tuple[ReviewModel, dict[str, Any]]:
    """Logistic regression of ``y`` (1: the model was wrong) on the rows of ``X`` (`features`),
    standardised, by maximum likelihood with an L2 penalty ``l2`` on the weights. The threshold
    is set on out-of-fold probabilities (``folds``-fold cross-validation, products shuffled by
    ``seed``): the highest that sends at least ``recall`` of the wrong models to review, so the
    share it sends is what a fresh product would see, not the fit's own optimism. Returns
    (model, figures: the products, the wrong ones, and out of fold the share sent and the
    wrong models sent)."""
    X, y = np.asarray(X, float), np.asarray(y, float)
    if X.ndim != 2 or X.shape[1] != len(FEATURES) or len(X) != len(y) or len(y) < 2 * folds:
        raise ValueError(f"expected at least {2 * folds} products of {len(FEATURES)} features, got {X.shape}")
    if not 0 < y.sum() < len(y):
        raise ValueError("the calibration products need both right and wrong models")
    oof = np.zeros(len(y))
    idx = np.random.default_rng(seed).permutation(len(y))
    for part in np.array_split(idx, folds):
        rest = np.setdiff1d(idx, part)
        if not 0 < y[rest].sum() < len(rest):
            raise ValueError("too few wrong models to cross-validate the threshold")
        mean, scale = _standardise(X[rest])
        w, _ = _logistic((X[rest] - mean) / scale, y[rest], l2)
        oof[part] = 1.0 / (1.0 + np.exp(-np.clip(((X[part] - mean) / scale) @ w[1:] + w[0], -50, 50)))
    wrong_p = np.sort(oof[y > 0])[::-1]
    need = int(math.ceil(recall * len(wrong_p)))
    thr = float(min(max(wrong_p[need - 1], 1e-6), 1 - 1e-6))
    mean, scale = _standardise(X)
    w, res = _logistic((X - mean) / scale, y, l2)
    model = ReviewModel(float(w[0]), w[1:], mean, scale, thr)
    sent = oof >= thr
    return model, {"products": int(len(y)), "wrong": int(y.sum()), "l2": l2, "recall": recall, "folds": folds,
                   "sent_out_of_fold": int(sent.sum()), "wrong_sent_out_of_fold": int((sent & (y > 0)).sum()),
                   "mean_nll": round(float(res.fun), 4), "converged": bool(res.success)}


def to_json(model: ReviewModel, figures: dict[str, Any], **record: Any) -> dict[str, Any]:
    """The document ``review.json`` holds."""
    return {"features": list(FEATURES), "bias": round(model.bias, 6),
            "weights": [round(float(v), 6) for v in model.weights], "mean": [round(float(v), 6) for v in model.mean],
            "scale": [round(float(v), 6) for v in model.scale], "threshold": round(model.threshold, 6),
            "calibration": figures, **record}
