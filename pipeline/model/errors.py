"""The modeling stage's error."""
from __future__ import annotations

from pipeline.errors import PipelineError


class ModelError(PipelineError):
    """The model cannot be built from the measurements."""
