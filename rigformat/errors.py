"""The error `read_rig` and `parse_rig` raise for a rig description that does not match the format."""
from __future__ import annotations


class RigFileError(ValueError):
    """A rig description that does not match the format: ``path`` (the file), ``field`` (where
    in it, e.g. ``cameras[3].K``; empty for the file as a whole), ``problem`` (what is there)
    and ``expected`` (what the format wants there)."""

    def __init__(self, path: str, field: str, problem: str, expected: str, label: str = ""):
        self.path, self.field, self.problem, self.expected = str(path), field, problem, expected
        where = f"{self.path}: {field}" if field else self.path
        if label:
            where += f" ({label})"
        super().__init__(f"{where} {problem}, expected {expected}")
