"""The `station` command line (README.md, Command line).

Exit codes: 0 success, 2 bad input (the message names what was wrong), 3 product not
catalogable (outputs still written), 1 any other failure.
"""
from __future__ import annotations

from station.cli.entry import _load, main

__all__ = ["main", "_load"]  # `_load` registers the commands without running the app (tests)
