"""Errors of the classify stage (all derive from `pipeline.errors.PipelineError`).

PipelineError
 +-- ClassifyError              the classify stage cannot run
      +-- ClassifierModelError  a shipped model is missing, unreadable or does not match MANIFEST.json
      |    +-- ModelChecksumError   a model file's sha256 differs from the one MANIFEST.json records
      +-- ViewsInputError       the views stage's silhouettes are missing or empty
"""
from __future__ import annotations

from pipeline.errors import PipelineError


class ClassifyError(PipelineError):
    """Base class of the classify stage's errors."""


class ClassifierModelError(ClassifyError):
    """A classifier model is missing, unreadable or does not match its manifest."""


class ModelChecksumError(ClassifierModelError):
    """A model file's sha256 is not the one recorded in MANIFEST.json: the station refuses it."""


class ViewsInputError(ClassifyError):
    """A silhouette of the views stage is missing, unreadable or empty."""
