"""Errors of the measurement stage (all derive from `pipeline.errors.PipelineError`).

MeasureError
 +-- EmptyViewError      a view holds no product (empty plate)
 +-- CutOffError         the product touches the border of a view: part of it is not seen
 +-- UnmeasurableError   the archetype's parameters cannot be read from these views
 +-- ModelFileError      the candidate choice's or the review's fitted model is missing or malformed
"""
from __future__ import annotations

from pipeline.errors import PipelineError


class MeasureError(PipelineError):
    """Base of the measurement stage's errors."""


class EmptyViewError(MeasureError):
    """A silhouette holds no product."""


class CutOffError(MeasureError):
    """The product's silhouette touches the border of its view."""


class UnmeasurableError(MeasureError):
    """The archetype's parameters cannot be measured from these views."""


class ModelFileError(MeasureError, ValueError):
    """A fitted model the stage needs (choice.json, review.json) is missing or not such a model."""
