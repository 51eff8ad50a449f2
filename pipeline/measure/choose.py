"""The choice among the measured candidate archetypes: their scores (the calibrated choice of
`pipeline.measure.choice`, or the hand-weighted one), the order they are kept in with the range
rule and Occam's rule (`candidate_order`, `choose_candidate`), the chosen one's calibrated
probability (`choice_probability`) and why it was kept over the classifier's first candidate, in
words (`choice_reason`)."""
from __future__ import annotations

from typing import Any

from pipeline.measure.config import MeasureConfig
from pipeline.measure.choice import CHOICE_PATH, load_choice, out_of_range
from pipeline.measure.errors import ModelFileError


NESTED_TOLERANCE = 0.1
NESTED_MARGIN_MM = 0.005
"""A simpler archetype whose profile residual is within 10% + 0.005 mm of a more complex one's fits
as well: nested fits of the same silhouettes end that far apart (a 4-profile bottle fitted as 4 and
as 5 profiles: 0.0242 and 0.0230 mm RMS)."""
NESTED_TOP_MARGIN_MM = 0.05
"""...and whose top outline residual is within 10% + 0.05 mm of its own: the sections must fit as
well (a one-profile bottle's ellipse is not a five-profile bottle's superellipse, though the
profiles of both fit)."""


def _legacy_scores(fits: list[dict[str, Any]], ok: list[int], cfg: MeasureConfig) -> dict[int, float]:
    """The hand-weighted score (``choice = "weighted"``) of the candidates it considers."""
    import math

    def prof(i: int) -> float:
        return fits[i].get("profile_rms_mm", fits[i]["rms_mm"])

    def worst_top_of(idx: list[int]) -> float:
        tops = [fits[i]["top_rms_mm"] for i in idx if fits[i].get("top_rms_mm") is not None]
        return max(tops) if tops else 0.0

    def misfit(i: int, worst_top: float) -> float:
        top = fits[i].get("top_rms_mm")
        return cfg.fit_weight_per_mm * prof(i) + cfg.top_weight_per_mm * (worst_top if top is None else top)

    if cfg.require_features:
        # an archetype whose measured features would not show (a bulging box measured with
        # bulges of 1 mm: the tents of a hull) is what its simpler neighbour is, unless every
        # neighbour that shows its own fits far worse
        shown = [i for i in ok if fits[i].get("shows_features") is not False]
        if shown:
            w = worst_top_of(ok)
            if min(misfit(i, w) for i in shown) <= min(misfit(i, w) for i in ok) + cfg.fit_weight_per_mm * cfg.feature_release_mm:
                ok = shown
    worst_top = worst_top_of(ok)
    return {i: math.log(max(fits[i].get("p", 0.0), cfg.min_candidate_p)) - misfit(i, worst_top) for i in ok}


def candidate_scores(fits: list[dict[str, Any]], cfg: MeasureConfig) -> dict[int, float]:
    """Candidate index -> score under ``cfg.choice``, for the candidates the choice considers."""
    ok = [i for i, f in enumerate(fits) if "rms_mm" in f and not f.get("error")]
    if cfg.choice == "calibrated":
        model = _choice_model(cfg)
        sc = model.scores(fits)
        return {i: sc[i] for i in ok if sc[i] is not None}
    return _legacy_scores(fits, ok, cfg)


def _choice_model(cfg: MeasureConfig):
    """The calibrated choice's model; a missing file is an error that names it, never a silent
    fall back to the hand-set weights."""
    model = load_choice(cfg.choice_file)
    if model is None:
        raise ModelFileError(f"the calibrated choice's model {cfg.choice_file or CHOICE_PATH} is missing "
                             "(set choice = 'weighted' for the hand-set weights)")
    return model


def _profile_rms(fit: dict[str, Any]) -> float:
    return fit.get("profile_rms_mm", fit["rms_mm"])


def _shape_bad(fit: dict[str, Any]) -> int:
    """How many of a candidate's shape parameters were measured out of range."""
    if "shape_out_of_range" in fit:
        return int(fit["shape_out_of_range"])
    try:
        return out_of_range(fit["archetype"], fit.get("measured") or {})[0]
    except Exception:  # noqa: BLE001 - an unknown archetype is as bad as out of range
        return 1


def fits_within_ranges(fits: list[dict[str, Any]], idx, cfg: MeasureConfig) -> list[int]:
    """The candidates of ``idx`` that fit (profile residual under ``max_rms_mm``) within their ranges."""
    return [i for i in idx if _shape_bad(fits[i]) == 0 and _profile_rms(fits[i]) <= cfg.max_rms_mm]


def nested(code: str, other: str) -> bool:
    """Whether ``code`` is of ``other``'s family and second level (Occam's rule compares them)."""
    return code[:2] == other[:2] and code[4:] == other[4:]


def candidate_order(fits: list[dict[str, Any]], cfg: MeasureConfig) -> list[int]:
    """The measured candidates' indices, the one to keep first, then by score.

    Scores come from the calibrated choice (`pipeline.measure.choice`, ``choice =
    "calibrated"``) or the hand-weighted one (``"weighted"``: ln max(p, min_candidate_p) -
    fit_weight_per_mm x profile residual - top_weight_per_mm x top residual, with
    `require_features`). Then two rules:

    - with ``range_rule``, a candidate measured with shape parameters outside their ranges or
      constraints loses to any that fits (profile residual under ``max_rms_mm``) within them (a
      five-profile bottle whose twelve parameters are out of range fits a pouch's hull, yet is
      no bottle);
    - Occam's rule: an archetype with more parameters can fit whatever a simpler one of the same
      family and apical part fits (a 5-profile bottle with one profile on the line through its
      neighbours is a 4-profile bottle), so among the candidates of the best one's family and
      second level whose profile and top residuals are no larger than its own (within the
      refinement's own scatter, `NESTED_TOLERANCE`, `NESTED_MARGIN_MM`, `NESTED_TOP_MARGIN_MM`),
      the one with the fewest parameters is kept.
    """
    scores = candidate_scores(fits, cfg)
    if not scores:
        return []

    def prof(i: int) -> float:
        return _profile_rms(fits[i])

    pool = list(scores)
    if cfg.range_rule and fits_within_ranges(fits, pool, cfg):
        pool = [i for i in pool if _shape_bad(fits[i]) == 0]
    k = max(pool, key=lambda i: (scores[i], -fits[i].get("parameters", 0)))
    code = fits[k]["archetype"] or ""
    limit = prof(k) * (1 + NESTED_TOLERANCE) + NESTED_MARGIN_MM
    top_k = fits[k].get("top_rms_mm")

    def top_as_good(i: int) -> bool:
        t = fits[i].get("top_rms_mm")
        return top_k is None or (t is not None and t <= top_k * (1 + NESTED_TOLERANCE) + NESTED_TOP_MARGIN_MM)

    near = [i for i in pool if nested(fits[i]["archetype"] or "", code) and prof(i) <= limit and top_as_good(i)]
    k = min(near, key=lambda i: (fits[i].get("parameters", 0), -scores[i]))
    return [k] + sorted((i for i in scores if i != k), key=lambda i: -scores[i])


def choice_reason(fits: list[dict[str, Any]], k: int, cfg: MeasureConfig) -> str:
    """Why candidate ``k`` was kept over the classifier's first choice ``fits[0]``, in words
    that match the numbers: a better fit, the range rule, Occam's rule or the calibrated score."""
    mine, theirs = fits[k], fits[0]
    rms = f"{mine['rms_mm']:.3f} against " + (f"{theirs['rms_mm']:.3f} mm RMS" if "rms_mm" in theirs
                                                else "unmeasurable")
    if "rms_mm" not in theirs or theirs.get("error"):
        return f"the classifier's {theirs['archetype']} could not be measured"
    if cfg.range_rule and _shape_bad(theirs) > 0 and _shape_bad(mine) == 0:
        return (f"the classifier's {theirs['archetype']} was measured with {_shape_bad(theirs)} shape "
                f"parameter(s) outside their ranges ({rms})")
    if (nested(mine["archetype"] or "", theirs["archetype"] or "")
            and mine.get("parameters", 0) < theirs.get("parameters", 0) and _profile_rms(mine) >= _profile_rms(theirs)):
        return (f"it has fewer parameters than the classifier's {theirs['archetype']} and fits as well, "
                f"within the fit's scatter ({rms})")
    if mine["rms_mm"] < theirs["rms_mm"]:
        return f"it fits the silhouettes better than the classifier's {theirs['archetype']} ({rms})"
    return (f"the calibrated candidate choice scores it above the classifier's {theirs['archetype']} "
            f"(classifier probability, fit per view and complexity; {rms})")


def choice_probability(fits: list[dict[str, Any]], k: int, cfg: MeasureConfig) -> float | None:
    """The calibrated probability that candidate ``k`` is the product's archetype: the softmax of
    the choice's scores over the measured candidates (a candidate left unmeasured could not have
    outscored the choice with a perfect fit; its real share is smaller still, and left out). None
    without the calibrated choice."""
    import math

    if cfg.choice != "calibrated":
        return None
    model = _choice_model(cfg)
    sc = model.scores(fits)
    if sc[k] is None:
        return None
    vals = [v for v in sc if v is not None]
    m = max(vals)
    return math.exp(sc[k] - m) / sum(math.exp(v - m) for v in vals)


def choose_candidate(fits: list[dict[str, Any]], cfg: MeasureConfig) -> int:
    """Index of the candidate archetype to keep (`candidate_order`'s first; 0 when none could
    be measured).

    ``fits``: per candidate ``{"archetype", "p" (classifier probability), "profile_rms_mm" (the
    refinement residual of the front/side profiles), "top_rms_mm" (`top_outline_rms`, None when
    the outline cannot be compared), "rms_mm" (both combined), "parameters" (count),
    "shows_features", "measured" (the parameters)}``, or ``{"error": ...}`` when it could not be
    measured."""
    order = candidate_order(fits, cfg)
    return order[0] if order else 0
