"""The archetypes of the five macro families. Each module exposes `ARCHETYPES`."""
