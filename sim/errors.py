"""The simulated rig's exceptions: one tree rooted in :class:`SimError`."""
from __future__ import annotations


class SimError(Exception):
    """Base of every error raised by the simulated rig."""


class RigError(SimError, ValueError):
    """A rig definition is invalid or names a camera, light or preset that does not exist."""


class ProductError(SimError, ValueError):
    """A product cannot be made: unknown archetype, bad parameter, unreadable or empty mesh file."""


class RenderError(SimError, RuntimeError):
    """The headless renderer could not be created or failed to render."""
