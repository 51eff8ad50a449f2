"""The measure stage's settings (``[pipeline.measure]``): `MeasureConfig`, every option with
its help text, recorded in the stage's ``stage.json``."""
from __future__ import annotations

from dataclasses import dataclass

from pipeline.stage import StageConfig, option


@dataclass
class MeasureConfig(StageConfig):
    """Settings of the measurement stage."""

    median_px: int = option(5, "Length of the 1D median filter along Z on the half-profiles, pixels.", min=1, max=31)
    max_nfev: int = option(80, "Most model evaluations of the least-squares refinement.", min=0, max=2000)
    max_rms_mm: float = option(0.6, "Refinement residual (RMS, mm) above which the fit needs review.", min=0.0)
    max_uncertainty_mm: float = option(2.0, "Parameter uncertainty (mm) above which it needs review.", min=0.0)
    profile_tolerance_mm: float = option(0.05, "Largest distance of the revolve profile's polyline from the measured points, mm.", min=0.001, max=5.0)
    profile_max_points: int = option(40, "Most points of the revolve profile.", min=4, max=400)
    recessed_lid: bool = option(True, "Model a rotational product's lid recessed inside a rim that its top shows (as deep as the rim band is tall).")
    rim_min_mm: float = option(0.4, "Least radius by which a rim stands out from the wall below it, mm.", min=0.05, max=10.0)
    rim_max_mm: float = option(10.0, "Tallest rim band at the top, mm.", min=1.0, max=50.0)
    round_circle_tolerance: float = option(0.012, "Top outline radius spread (std / mean) under which a product is rotational.", min=0.0, max=0.5)
    choice: str = option("calibrated", "How the candidate archetypes are weighed (`candidate_order`): 'calibrated', the conditional logit fitted on rig captures (pipeline/measure/choice.json, `benchmarks/measure_rig.py --fit-choice`), or 'weighted', the hand-set weights below.", choices=("calibrated", "weighted"))
    range_rule: bool = option(True, "A candidate measured with shape parameters out of their ranges loses to any that fits (profile residual under max_rms_mm) within them (`candidate_order`).")
    review: str = option("calibrated", "How a product measured among the classifier's candidates is sent to review: 'calibrated', where the logistic model fitted on rig captures (pipeline/measure/review.py, review.json, `benchmarks/measure_rig.py --fit-review`) gives a probability of a wrong model of at least its threshold (the rules below then only warn), or 'rules', where any rule sends it (a residual over max_rms_mm, an uncertainty over max_uncertainty_mm, a parameter out of range, a choice probability under review_choice_p). A product measured as one given archetype is always weighed by the rules.", choices=("calibrated", "rules"))
    no_fit_mm: float = option(5.0, "Measured among the classifier's candidates, a product whose chosen archetype fits its front/side profiles or its top outline worse than this (mm RMS) is not catalogable: no archetype of the catalog describes it (a toy car, a star-shaped box). Its measurements stay for the operator, no model is built and the job goes to review. Set from the catalogable products of calibration seeds 611 and 612 (docs/noncatalogable.md). 0: off.", min=0.0)
    review_file: str = option("", "The calibrated review's model (empty: the shipped pipeline/measure/review.json).")
    review_p: float = option(0.0, "With the calibrated review, the probability of a wrong model from which the product needs review (0: the review model's own threshold, set to send at least 90% of its calibration products' wrong models).", min=0.0, max=1.0)
    review_choice_p: float = option(0.8, "With the rules review and the calibrated choice, a product whose chosen candidate's probability (`choice_probability`) is under this needs review.", min=0.0, max=1.0)
    choice_file: str = option("", "The calibrated choice's weights (empty: the shipped pipeline/measure/choice.json).")
    prune_candidates: bool = option(True, "With the calibrated choice, measure a candidate only while a perfect fit could still make it the choice (`measure_candidates_pruned`): the same choice as measuring every candidate, in a fraction of the time.")
    verify_candidates: bool = option(True, "Measure each of the classifier's candidate archetypes and keep the one whose model fits the silhouettes best (`choose_candidate`).")
    fit_weight_per_mm: float = option(20.0, "Choosing among the classifier's candidates (`choose_candidate`): each scores ln(probability) - this x its front/side profile residual (mm RMS) - `top_weight_per_mm` x its top outline residual; a profile fit 0.1 mm worse costs a factor e^2 = 7.4 in the classifier's odds. Set on exact views and on reconstructions (docs/classifier.md, section The station's choice).", min=0.0, max=1000.0)
    require_features: bool = option(True, "Choosing among the candidates, leave out those whose measured parameters do not show the features that tell their archetype from its neighbours (the catalog's sampling predicate: bulges, domes, tapers of at least max(3 mm, 2%)), unless none does.")
    feature_release_mm: float = option(1.0, "With require_features, the candidates whose features do not show are left out only when one that shows them fits within this much of the best fit (its residual weighed as in the choice, in mm of profile residual): a fit worse by more than that says the features are there, measured under the catalog's size.", min=0.0, max=100.0)
    feature_scale: float = option(1.0, "With require_features, the share of the catalog's visible size (max(3 mm, 2% of the largest size)) a measured feature must reach: below 1 leaves a margin for measurement error.", min=0.0, max=2.0)
    min_candidate_p: float = option(0.01, "Choosing among the candidates, the classifier's probability of a candidate counts as at least this much: its odds are a prior, not a veto (a tube whose top outline passed the rotational test got p = 0 outside families 04/05, yet fit 0.15 mm RMS against 0.33 for the best bottle). At 0.01 a candidate the classifier ruled out needs a profile residual better by 0.23 mm than a candidate of probability 1 to win.", min=1e-6, max=0.5)
    workers: int = option(2, "Candidate archetypes measured side by side in this many worker processes (1: one after the other in the stage's own process). The fits are interpreted Python over numpy, which threads would not run side by side.", min=1, max=16)
    top_weight_per_mm: float = option(3.0, "The same for the top outline's residual (mm RMS), which is noisier than the profiles' (about 0.1 mm for the right archetype on exact views, 0.4 at worst): a candidate whose top outline cannot be compared takes the worst residual of the others.", min=0.0, max=1000.0)
