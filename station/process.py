"""The pipeline chain on one capture folder (`station process`, `station bench`): the stages
of `station.stages` after the capture, resumable, and the job's report.json."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable

from pipeline.errors import PipelineError
from station.errors import StationError
from station.stages import PipelineOptions, stage_failure

MODES = ("calibrated", "sfm")


class ProcessInputError(StationError):
    """The capture folder, the job folder or an option is not what `process` expects."""


def link_capture(capture_dir: Path, job_dir: Path) -> None:
    """The job's ``capture/`` is the given capture folder (linked, never copied or changed)."""
    dest = job_dir / "capture"
    if dest.is_symlink() and dest.resolve() == capture_dir.resolve():
        return
    if dest.exists() or dest.is_symlink():
        raise ProcessInputError(f"{job_dir} already holds another capture ({dest}); choose an empty job folder")
    job_dir.mkdir(parents=True, exist_ok=True)
    os.symlink(capture_dir.resolve(), dest, target_is_directory=True)


def preload_cad_kernel() -> None:
    """Import the CAD kernel (cadquery, OCP: a few seconds) in a background thread, so that the
    model stage does not wait for it after reconstruction (which spends most of its time in
    OpenCV and numpy, outside the interpreter lock)."""
    import sys
    import threading

    if "cadquery" in sys.modules:
        return

    def load() -> None:
        try:
            import cadquery  # noqa: F401
        except Exception:  # the model stage reports it when it needs it
            pass

    threading.Thread(target=load, name="preload-cadquery", daemon=True).start()


def process_capture(capture_dir: Path, job_dir: Path, mode: str | None = "calibrated", archetype: str | None = None,
                    on_stage: Callable[[str], None] | None = None,
                    pipeline: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """Run reconstruct .. validate on ``capture_dir`` into ``job_dir``; return report.json.

    Finished stages are kept (a job folder resumes after its last finished stage). With
    ``archetype`` the measurement uses that code instead of the classifier's. ``pipeline``
    holds the stages' options (``[pipeline.<stage>]`` tables of a configuration); ``mode``,
    when given, is the reconstruction's. Raises
    ProcessInputError for a bad capture folder or option. A stage that fails leaves report.json
    with its ``error`` (stage, type, message) beside what the stages before it found, and raises
    its error: the stages' own (`pipeline.errors.PipelineError`) as they come, any other as a
    `StageFailure` naming the stage.
    """
    from pipeline.stage import write_json
    from station.stages import STAGES, compose_report, finished

    capture_dir, job_dir = Path(capture_dir), Path(job_dir)
    pipeline = {k: dict(v) for k, v in (pipeline or {}).items()}
    if mode is None:
        mode = pipeline.get("reconstruct", {}).get("mode", "calibrated")
    if mode not in MODES:
        raise ProcessInputError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if not (capture_dir / "rig.json").is_file() or not (capture_dir / "images").is_dir():
        raise ProcessInputError(f"{capture_dir} is not a capture folder: expected rig.json and images/")
    if archetype is not None:
        import catalog

        try:
            catalog.get(archetype)
        except catalog.UnknownArchetype as exc:
            raise ProcessInputError(str(exc)) from None
    link_capture(capture_dir, job_dir)
    if archetype is not None:
        write_json(job_dir / "overrides.json", {"archetype": archetype})
    pipeline.setdefault("reconstruct", {})["mode"] = mode
    settings = PipelineOptions(pipeline)
    stages = [s for s in STAGES if s.name != "capture"]
    if not finished(job_dir, "model"):
        preload_cad_kernel()
    for st in stages:
        if finished(job_dir, st.name):
            continue
        if on_stage is not None:
            on_stage(st.name)
        try:
            st.run(job_dir, settings)
        except Exception as exc:
            failure = stage_failure(st.name, exc)
            report = compose_report(job_dir, stages, error=failure.record)
            write_json(job_dir / "report.json", report)
            if isinstance(exc, PipelineError):
                raise
            raise failure from exc
    report = compose_report(job_dir, stages)
    write_json(job_dir / "report.json", report)
    return report
