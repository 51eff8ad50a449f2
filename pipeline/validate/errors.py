"""The validation stage's error."""
from __future__ import annotations

from pipeline.errors import PipelineError


class ValidationError(PipelineError):
    """The reference mesh or the model cannot be compared."""
