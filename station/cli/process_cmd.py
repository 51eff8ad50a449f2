"""`station process CAPTURE_DIR --out JOB_DIR`: the whole pipeline on one capture folder."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from station.cli.apps import app
from station.cli.common import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_NOT_CATALOGABLE, emit_json, fail


@app.command("process")
def process(
    capture_dir: Path = typer.Argument(..., help="Capture folder (images/, rig.json, capture.json)."),
    out: Path = typer.Option(..., "--out", help="Job folder to write (stage folders and report.json)."),
    mode: Optional[str] = typer.Option(None, "--mode", help="Reconstruction mode: calibrated or sfm "
                                       "(default: the configuration's, else calibrated)."),
    config: Optional[Path] = typer.Option(None, "--config", help="Station configuration (TOML): its "
                                          "[pipeline.<stage>] tables set the stages' options, checked before "
                                          "any stage runs; each stage records them in its stage.json."),
    archetype: Optional[str] = typer.Option(None, "--archetype", help="Use this archetype code instead of the classifier's."),
    json_out: bool = typer.Option(False, "--json", help="Print report.json."),
) -> None:
    """Run reconstruct, views, classify, measure, model (and validate, where the capture has
    ground truth) on one capture folder; write report.json. A job folder that was interrupted
    resumes after its last finished stage."""
    from pipeline.errors import CaptureFolderError, StageConfigError, PipelineError, StageInputError
    from station.process import ProcessInputError, process_capture

    from station.errors import SettingsError

    try:
        pipeline = _pipeline_options(config)
        report = process_capture(capture_dir, out, mode, archetype,
                                 on_stage=lambda name: typer.echo(f"{name} ...", err=True), pipeline=pipeline)
    except SettingsError as exc:
        fail(str(exc), EXIT_BAD_INPUT)
    except ProcessInputError as exc:
        fail(str(exc), EXIT_BAD_INPUT)
    except (StageInputError, CaptureFolderError, StageConfigError) as exc:
        fail(str(exc), EXIT_BAD_INPUT)
    except PipelineError as exc:
        fail(_failure_message(exc, out), EXIT_FAILURE)
    if json_out:
        emit_json(report)
    else:
        t = report["timings_s"].get("total", 0.0)
        typer.echo(f"{report.get('archetype') or 'not catalogable'}: report {out / 'report.json'} ({t:.1f} s)")
    if report.get("catalogable") is False:
        raise typer.Exit(EXIT_NOT_CATALOGABLE)


def _pipeline_options(config: Path | None) -> dict:
    """The ``[pipeline.*]`` tables of the configuration file, checked (`station.stages.check_pipeline`)."""
    from station.config import load_settings
    from station.stages import check_pipeline

    if config is None:
        return {}
    settings = load_settings(config)
    check_pipeline(settings.pipeline)
    return settings.pipeline


def _failure_message(exc: Exception, out: Path) -> str:
    """The stage that failed and its error, and where its report is (a failed stage leaves one)."""
    import json

    path = out / "report.json"
    try:
        err = json.loads(path.read_text()).get("error") or {}
    except (OSError, ValueError):
        return str(exc)
    stage = err.get("stage")
    msg = str(exc)
    if stage and not msg.startswith(f"{stage}: "):
        msg = f"{stage}: {msg}"
    return f"{msg} (the report, with what the stages before found: {path})"
