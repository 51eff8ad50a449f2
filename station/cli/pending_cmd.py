"""Commands whose pipeline stages are not built yet. Each says so and exits 1."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from station.cli.apps import app
from station.cli.common import not_yet


@app.command("bench")
def bench(
    synthetic: int = typer.Option(0, "--synthetic", help="Number of random catalog products."),
    seed: int = typer.Option(0, "--seed", help="Random seed."),
    real: Optional[Path] = typer.Option(None, "--real", help="Folder with manifest.json of real scans."),
    out: Path = typer.Option(..., "--out", help="Output folder (bench.json, bench.md)."),
) -> None:
    """Capture and process products end to end; write bench.json and bench.md."""
    not_yet("station bench")


