"""The pipeline's exception tree.

Every error raised by a pipeline stage derives from `PipelineError`, so the station can
turn any of them into a failed job state with the message as its reason. Messages name
the file, view or parameter and say what was expected.

PipelineError
 +-- CaptureFolderError    the capture folder does not match its contract
 |    +-- ImageError       an image is missing, empty, unreadable or of the wrong size
 +-- StageConfigError      a stage configuration value is out of range
 +-- SegmentationError     no product could be separated from the background
 +-- ReconstructionError   the views do not agree on a product (empty hull, ...)
 +-- StageInputError       a stage's input folder (an earlier stage's output) is missing
"""
from __future__ import annotations


class PipelineError(Exception):
    """Base class of every error raised by a pipeline stage."""


class CaptureFolderError(PipelineError):
    """The capture folder (images/, rig.json, capture.json) does not match its contract."""


class ImageError(CaptureFolderError):
    """An image is missing, empty, unreadable or does not match its camera in rig.json."""


class StageConfigError(PipelineError):
    """A stage configuration value is out of range."""


class SegmentationError(PipelineError):
    """The product could not be separated from the backdrop and plate."""


class ReconstructionError(PipelineError):
    """The silhouettes do not carve a product (empty or degenerate hull)."""


class StageInputError(PipelineError):
    """A stage's input (an earlier stage's output folder) is missing or incomplete."""
