"""Exit codes and error reporting shared by every command (README.md, Command line)."""
from __future__ import annotations

import json
import sys
from typing import Any, NoReturn

import typer

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2
EXIT_NOT_CATALOGABLE = 3


def fail(message: str, code: int = EXIT_FAILURE) -> NoReturn:
    """Print `message` to stderr as `station: error: ...` and exit with `code`."""
    typer.echo(f"station: error: {message}", err=True)
    raise typer.Exit(code)


def emit_json(obj: Any) -> None:
    json.dump(obj, sys.stdout, indent=2, sort_keys=False)
    sys.stdout.write("\n")


def parse_sets(pairs: list[str]) -> dict[str, float]:
    """`--set NAME=VALUE` options (mm) as a dict; exits 2 naming a malformed one."""
    out: dict[str, float] = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or not name.strip():
            fail(f"--set {pair!r}: expected NAME=VALUE (millimetres)", EXIT_BAD_INPUT)
        try:
            out[name.strip()] = float(value)
        except ValueError:
            fail(f"--set {name.strip()}: expected a number in mm, got {value!r}", EXIT_BAD_INPUT)
    return out
