"""The measurement stage: an archetype's parameters from the orthographic silhouettes
(paper, section 3.4).

    from pipeline.measure import MeasureConfig, measure_views
    result = measure_views(Path("job"), "050302")   # reads job/views/, writes job/measure/

Steps: silhouette curves of the front, right (side) and top views (`cv2.findContours`,
sub-pixel edges, 1D median filter; `pipeline.measure.silhouette`); derivative analysis of the
half-front and half-side profiles placing the archetype's reference geometries in Z, sizes
read at those heights (`pipeline.measure.derivative`, by the reader the archetype's catalog
recipe names in `pipeline.measure.families`); refinement by least squares over the
archetype's parameters against the model's own silhouettes, residual reported
(`pipeline.measure.fit`); section-shape parameters fitted to the top outline (corner radius)
or, for a bottle's squareness, to the half-profile of the diagonal ``front_right`` view, which
sees every section's shape (the top outline shows only the widest sections; without the
diagonal view the top outline is used). Rotational products (families 04 and 05 with circular top views) also get their
(radius, z) profile points straight from the silhouettes, for `catalog.revolve`; where the top
shows a rolled rim (a band standing out from the wall and falling again at the crest, as a
can's seam), the lid is modeled recessed inside it, as deep as the rim band is tall: the
silhouettes cannot see into a rim (`top_rim`, `recessed_lid`; ``recessed_lid=False`` turns it
off). The stations of a smooth (PCHIP) body that the derivative analysis cannot place are
searched on the profiles themselves (`pipeline.measure.stations.smooth_station_search`).

Outputs under ``job/measure/``:
  ``measurements.json``  archetype, rotational, parameters (name -> value), and per parameter
                         its view, the curve feature it came from, the first (derivative
                         analysis) and refined values, its uncertainty, its range and whether it
                         is in range and meets the catalog's constraints; the refinement's
                         residual; ``needs_review`` and its reasons; the revolve ``profile``
                         and, where the top has one, its ``rim`` (wall, crest and lid radii,
                         lid depth, mm);
  ``candidates.json``    the other measured candidates' documents, best first (the model
                         stage's fallbacks), where the classifier's candidates were measured;
  ``stage.json``         every candidate's fit entry, the choice, its probability and reason.

A value out of its range is reported (``needs_review``), never clamped here. Empty views and a
product cut off by the view border raise `EmptyViewError` / `CutOffError`.

The package's modules, one responsibility each (this module re-exports their public names):

  `pipeline.measure.config`     `MeasureConfig`, the stage's options;
  `pipeline.measure.stage`      `measure_views`: the stage on a job folder and its files;
  `pipeline.measure.candidate`  `measure` / `measure_candidate`: one archetype on the views;
  `pipeline.measure.pool`       the worker processes: `measure_candidates`, `measure_candidates_pruned`;
  `pipeline.measure.choose`     the candidate order and its rules (`candidate_order`,
                                `choose_candidate`, `choice_probability`, `choice_reason`);
  `pipeline.measure.choice`     the calibrated choice's model (choice.json);
  `pipeline.measure.review`     the calibrated review's model (review.json) and its decision;
  `pipeline.measure.ranges`     parameters against their catalog ranges and constraints;
  `pipeline.measure.roof`       a visual hull's roof over a flat top;
  `pipeline.measure.rims`       a rolled rim round a rotational top and the recessed lid;
  `pipeline.measure.retries`    the refinement's second tries (stations, apical part, held bands);
  `pipeline.measure.families`   the readers of first values (`READERS`), one per kind of archetype:
                                each archetype names its reader and settings in its catalog recipe
                                (`catalog.recipe.MeasureRecipe`);
  `pipeline.measure.derivative` the derivative analysis (slope changes, walks, end values);
  `pipeline.measure.stations`   a bottle body's profile stations searched on the profiles;
  `pipeline.measure.silhouette`, `fit`, `outlines`: the profiles, the least-squares refinement and
                                the model's own outlines.
"""
from __future__ import annotations

from pipeline.measure.candidate import (DIAGONAL, TOP_ANGLES, corner_radius_initial, is_round, measure,
                                        measure_candidate, revolve_profile, shows_features, top_outline_rms)
from pipeline.measure.choose import (NESTED_MARGIN_MM, NESTED_TOLERANCE, NESTED_TOP_MARGIN_MM, candidate_order,
                                     candidate_scores, choice_probability, choice_reason, choose_candidate)
from pipeline.measure.config import MeasureConfig
from pipeline.measure.errors import CutOffError, EmptyViewError, MeasureError, UnmeasurableError
from pipeline.measure.pool import measure_candidates, measure_candidates_pruned
from pipeline.measure.rims import recessed_lid, top_rim
from pipeline.measure.roof import roof_start
from pipeline.measure.stage import STAGE, measure_views

__all__ = ["MeasureConfig", "measure_views", "measure", "measure_candidate", "measure_candidates", "choose_candidate",
           "candidate_order", "candidate_scores", "choice_probability", "choice_reason", "measure_candidates_pruned",
           "shows_features", "top_outline_rms", "MeasureError", "EmptyViewError", "CutOffError", "UnmeasurableError",
           "revolve_profile", "top_rim", "recessed_lid", "is_round", "corner_radius_initial", "roof_start", "STAGE",
           "TOP_ANGLES", "DIAGONAL", "NESTED_TOLERANCE", "NESTED_MARGIN_MM", "NESTED_TOP_MARGIN_MM"]
