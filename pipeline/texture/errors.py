"""The texture stage's error."""
from __future__ import annotations

from pipeline.errors import PipelineError


class TextureError(PipelineError):
    """The model cannot be textured from the capture: its inputs do not match one another (a
    mask or an image that does not fit its camera, a model without a surface to bake)."""
