"""`station bench`: the end-to-end benchmark on the simulated rig."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from station.cli.apps import app
from station.cli.common import EXIT_BAD_INPUT, emit_json, fail


@app.command("bench")
def bench(
    synthetic: int = typer.Option(0, "--synthetic", help="Number of random catalog products."),
    seed: int = typer.Option(0, "--seed", help="Seed of the products, their placement and the sensor noise."),
    real: Optional[Path] = typer.Option(None, "--real", help="Folder with manifest.json of real scans."),
    out: Path = typer.Option(..., "--out", help="Output folder (bench.json, bench.md, products/)."),
    rig: str = typer.Option("default", "--rig", help="Simulated rig preset: default or ci."),
    width: Optional[int] = typer.Option(None, "--width", help="Image width override, pixels."),
    height: Optional[int] = typer.Option(None, "--height", help="Image height override, pixels."),
    given_code: bool = typer.Option(False, "--given-code", help="Give the true archetype to the pipeline (synthetic)."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Capture and process products end to end; write bench.json and bench.md."""
    from station.bench import BenchConfig, BenchError, run_bench

    cfg = BenchConfig(out=out, synthetic=synthetic, seed=seed, real=real, rig=rig, width=width, height=height,
                      given_code=given_code)
    try:
        doc = run_bench(cfg, log=lambda line: typer.echo(line, err=True))
    except BenchError as exc:
        fail(str(exc), EXIT_BAD_INPUT)
    if json_out:
        emit_json(doc["summary"])
    else:
        typer.echo(f"wrote {out / 'bench.json'} and {out / 'bench.md'} ({doc['wall_s']:.0f} s)")
