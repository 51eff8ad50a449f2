"""The station's exception tree.

StationError
 +-- SettingsError     a configuration value is missing or wrong (names the field)
 +-- JobError          a job request that cannot be carried out (unknown job, wrong state)
 +-- UploadError       an uploaded capture archive is refused (names the member and why)
 +-- EstopEngaged      the rig e-stop is engaged: captures are refused until it is cleared
"""
from __future__ import annotations


class StationError(Exception):
    """Base class of every error raised by the station."""


class SettingsError(StationError):
    """A configuration value is missing or wrong."""


class JobError(StationError):
    """A job request that cannot be carried out (unknown job, wrong state, unknown stage)."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


class UploadError(StationError):
    """An uploaded archive is refused; ``status`` is the HTTP status to answer with."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


class EstopEngaged(StationError):
    """The e-stop is engaged: the rig refuses to capture until it is cleared."""
