"""The `station` command's entry point: loads the command modules, then runs the app.

Exit codes: 0 success, 2 bad input (the message names what was wrong), 3 product not
catalogable (outputs still written), 1 any other failure.
"""
from __future__ import annotations

import importlib

from station.cli.apps import app

# Each module registers its commands on the apps of `station.cli.apps`.
_COMMAND_MODULES = ("catalog_cmd", "sim_cmd", "rig_cmd", "serve_cmd", "process_cmd", "bench_cmd", "train_cmd")


def _load() -> None:
    for name in _COMMAND_MODULES:
        try:
            importlib.import_module(f"station.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"station.cli.{name}":
                raise


def main() -> None:
    _load()
    app()
