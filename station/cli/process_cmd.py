"""`station process CAPTURE_DIR --out JOB_DIR`: the whole pipeline on one capture folder."""
from __future__ import annotations

import os
from pathlib import Path
from types import SimpleNamespace
from typing import Optional

import typer

from station.cli.apps import app
from station.cli.common import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_NOT_CATALOGABLE, emit_json, fail


def _link_capture(capture_dir: Path, job_dir: Path) -> None:
    """The job's `capture/` is the given capture folder (linked, never copied or changed)."""
    dest = job_dir / "capture"
    if dest.is_symlink() and dest.resolve() == capture_dir.resolve():
        return
    if dest.exists() or dest.is_symlink():
        fail(f"{job_dir} already holds another capture ({dest}); choose an empty --out", EXIT_BAD_INPUT)
    job_dir.mkdir(parents=True, exist_ok=True)
    os.symlink(capture_dir.resolve(), dest, target_is_directory=True)


@app.command("process")
def process(
    capture_dir: Path = typer.Argument(..., help="Capture folder (images/, rig.json, capture.json)."),
    out: Path = typer.Option(..., "--out", help="Job folder to write (stage folders and report.json)."),
    mode: str = typer.Option("calibrated", "--mode", help="Reconstruction mode: calibrated or sfm."),
    archetype: Optional[str] = typer.Option(None, "--archetype", help="Use this archetype code instead of the classifier's."),
    json_out: bool = typer.Option(False, "--json", help="Print report.json."),
) -> None:
    """Run reconstruct, views, classify, measure, model (and validate, where the capture has
    ground truth) on one capture folder; write report.json. A job folder that was interrupted
    resumes after its last finished stage."""
    from pipeline.errors import CaptureError, ConfigError, PipelineError, StageInputError
    from pipeline.stage import write_json
    from station.stages import STAGES, compose_report, finished

    if mode not in ("calibrated", "sfm"):
        fail(f"--mode must be 'calibrated' or 'sfm', got {mode!r}", EXIT_BAD_INPUT)
    if not (capture_dir / "rig.json").is_file() or not (capture_dir / "images").is_dir():
        fail(f"{capture_dir} is not a capture folder: expected rig.json and images/", EXIT_BAD_INPUT)
    if archetype is not None:
        import catalog

        try:
            catalog.get(archetype)
        except catalog.UnknownArchetype as exc:
            fail(str(exc), EXIT_BAD_INPUT)
    _link_capture(capture_dir, out)
    if archetype is not None:
        write_json(out / "overrides.json", {"archetype": archetype})
    settings = SimpleNamespace(pipeline={"reconstruct": {"mode": mode}})
    stages = [s for s in STAGES if s.name != "capture"]
    for st in stages:
        if finished(out, st.name):
            continue
        typer.echo(f"{st.name} ...", err=True)
        try:
            st.run(out, settings)
        except (StageInputError, CaptureError, ConfigError) as exc:
            fail(f"{st.name}: {exc}", EXIT_BAD_INPUT)
        except PipelineError as exc:
            fail(f"{st.name}: {exc}", EXIT_FAILURE)
    report = compose_report(out, stages)
    write_json(out / "report.json", report)
    if json_out:
        emit_json(report)
    else:
        t = report["timings_s"].get("total", 0.0)
        typer.echo(f"{report.get('archetype') or 'not catalogable'}: report {out / 'report.json'} ({t:.1f} s)")
    if report.get("catalogable") is False:
        raise typer.Exit(EXIT_NOT_CATALOGABLE)
