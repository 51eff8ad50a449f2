"""The ordered pipeline stages a job goes through, and the job folder they share.

Job folder (``<data_dir>/jobs/<id>``)::

    capture/           the capture folder (images/, rig.json, capture.json) + stage.json
    reconstruct/ ...   one folder per stage, each with its stage.json (pipeline.stage)
    overrides.json     operator's archetype / parameter overrides (read by the measure and model stages)
    report.json        the job's report (docs/architecture.md), written when the last stage finished

A stage is a function ``stage(job_dir: Path, settings) -> None`` that writes
``job_dir/<name>/`` and its ``stage.json`` (atomically: `pipeline.stage.open_stage`); its
``settings`` are the service's (`station.config.Settings`) or, for the processing stages, the
pipeline's options alone (`PipelineOptions`). Its inputs are the job folder's files and the
arguments it is called with: nothing is rewritten for it (the operator's parameters reach the
model builder as an argument, `model_stage`). A stage is finished when its folder holds a
complete ``stage.json``; a job resumes at the first stage that is not. ``STAGES`` below is the
one list to extend when a stage is added. The station's workers give a stage a private run
folder as ``job_dir`` (`open_run`: the job's entries linked in) and move what it wrote into the
job folder while they own the job (`commit_run`).

The module holds the stage functions and `STAGES`; the `Stage` record and the stage settings
(`station.stage_core`), the run folders (`station.stage_runs`), the operator's overrides
(`station.overrides`) and the report (`station.report`) are imported from here too.
"""
from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.stage import open_stage, write_json
from station.errors import SettingsError
from station.overrides import applicable_overrides, overrides
from station.report import compose_report, measured_overlays
from station.rig import capture_job
from station.stage_core import (OWN_PACKAGES, PipelineOptions, Stage, StageFailure, StageFn, StageSettings, finished,
                                first_unfinished, load_stages, read_doc, relative_paths, stage_config, stage_failure,
                                stage_options)
from station.stage_runs import RUN_OWNER, clear_leftovers, commit_run, drop_run, open_run

if TYPE_CHECKING:
    from station.config import Settings

__all__ = ["OWN_PACKAGES", "RUN_OWNER", "STAGES", "PipelineOptions", "Stage", "StageFailure", "StageFn",
           "StageSettings", "applicable_overrides", "capture_stage", "check_pipeline", "classify_stage",
           "clear_leftovers", "commit_run", "compose_report", "drop_run", "finished", "first_unfinished",
           "load_stages", "measure_stage", "measured_overlays", "model_stage", "open_run", "overrides",
           "read_doc", "reconstruct_stage", "relative_paths", "skip_stage", "stage_config", "stage_failure",
           "stage_options", "texture_stage", "validate_stage", "views_stage"]


def check_pipeline(pipeline: dict[str, Any] | None, stages: list[Stage] | None = None) -> dict[str, Any]:
    """Every ``[pipeline.<stage>]`` table checked against its stage's config (`Stage.config`; the
    stages default to `STAGES`): a table of no stage, an unknown option, a wrong type or a value
    out of range is a `SettingsError` naming it, when the settings load, not in a worker.
    Returns stage name -> its config."""
    pipeline = pipeline or {}
    stages = STAGES if stages is None else stages
    names = [st.name for st in stages]
    unknown = sorted(set(pipeline) - set(names))
    if unknown:
        raise SettingsError(f"[pipeline.{unknown[0]}]: no such stage; the stages are {', '.join(names)}")
    bare = [st.name for st in stages if st.name in pipeline and not st.options]
    if bare:
        raise SettingsError(f"[pipeline.{bare[0]}]: the {bare[0]} stage takes no options; the stages with "
                            f"options are {', '.join(st.name for st in stages if st.options)}")
    out = {}
    for st in stages:
        if st.name in pipeline and st.config:
            mod, cls = st.config.split(":")
            out[st.name] = stage_config(getattr(importlib.import_module(mod), cls), PipelineOptions(pipeline), st.name)
    return out


# ---------------------------------------------------------------------- pipeline stages
# Each processing stage imports its pipeline module (OpenCV, SciPy, the CAD kernel: seconds)
# when it runs, so that the service, the settings check and the report need none of them.
def capture_stage(job_dir: Path, settings: "Settings") -> None:
    """Takes the capture on the rig (see `station.rig`); run by the capture worker."""
    capture_job(job_dir, settings)


def reconstruct_stage(job_dir: Path, settings: StageSettings) -> None:
    from pipeline.reconstruct import ReconstructConfig, reconstruct

    reconstruct(job_dir / "capture", job_dir, stage_config(ReconstructConfig, settings, "reconstruct"))


def views_stage(job_dir: Path, settings: StageSettings) -> None:
    from pipeline.views import ViewsConfig, make_views

    make_views(job_dir, stage_config(ViewsConfig, settings, "views"), capture_dir=job_dir / "capture")


def classify_stage(job_dir: Path, settings: StageSettings) -> None:
    from pipeline.classify import ClassifyConfig, classify

    classify(job_dir, stage_config(ClassifyConfig, settings, "classify"))


def skip_stage(job_dir: Path, name: str, reason: str, **results: Any) -> None:
    """Finish stage ``name`` without outputs (e.g. a product that is not catalogable)."""
    with open_stage(job_dir, name, inputs={}, config=None) as st:
        st.results.update({"skipped": reason, **results})
        st.warn(f"skipped: {reason}")


def _results(job_dir: Path, name: str) -> dict[str, Any]:
    """The ``results`` of stage ``name``'s ``stage.json`` ({} where there are none)."""
    return read_doc(Path(job_dir) / name / "stage.json").get("results") or {}


def measure_stage(job_dir: Path, settings: StageSettings) -> None:
    """Measures the classified archetype (or the operator's, from ``overrides.json``)."""
    from pipeline.measure import MeasureConfig, measure_views

    given = overrides(job_dir).get("archetype")
    cls = _results(job_dir, "classify")
    code = given or cls.get("archetype")
    if not code:
        skip_stage(job_dir, "measure", "the product is not catalogable", catalogable=False)
        return
    candidates, confidence = None, None
    if not given:
        # The classifier's candidates are measured too and the best fit is kept: on views
        # reconstructed through the rig its first choice is often a near miss.
        cls_doc = read_doc(Path(job_dir) / "classify" / "classification.json")
        candidates = [c for c in cls_doc.get("candidates") or [] if c.get("archetype")]
        confidence = cls_doc.get("confidence") if isinstance(cls_doc.get("confidence"), dict) else None
    measure_views(job_dir, code, stage_config(MeasureConfig, settings, "measure"), candidates=candidates,
                  confidence=confidence)


def _amend_stage(stage_dir: Path, results: dict[str, Any], warnings: list[str]) -> None:
    """Add ``results`` and ``warnings`` to a finished stage's ``stage.json``."""
    path = Path(stage_dir) / "stage.json"
    doc = read_doc(path)
    if not doc or not (results or warnings):
        return
    doc.setdefault("results", {}).update(results)
    doc["warnings"] = list(doc.get("warnings") or []) + warnings
    write_json(path, doc)


def model_stage(job_dir: Path, settings: StageSettings) -> None:
    """Builds the model from the measurements, with the operator's parameters where given
    (`applicable_overrides`; the model's ``stage.json`` records them as
    ``results.operator_parameters``); an override left out is a warning and needs review."""
    from pipeline.model import ModelConfig, build_model

    measured = _results(job_dir, "measure")
    if measured.get("skipped"):
        skip_stage(job_dir, "model", "nothing was measured")
        return
    if measured.get("catalogable") is False:
        skip_stage(job_dir, "model", "no archetype of the catalog fits the product (the measure stage's finding)")
        return
    cfg = stage_config(ModelConfig, settings, "model")
    doc = read_doc(job_dir / "measure" / "measurements.json")
    params, dropped = applicable_overrides(job_dir, doc)
    build_model(job_dir, cfg, parameters=params or None)
    _amend_stage(job_dir / "model", {"needs_review": True} if dropped else {}, dropped)


def texture_stage(job_dir: Path, settings: StageSettings) -> None:
    """Bakes the product's appearance from the capture onto the model (where one was built)."""
    from pipeline.texture import TextureConfig, texture_model

    if _results(job_dir, "model").get("skipped") or not (job_dir / "model" / "model.json").is_file():
        skip_stage(job_dir, "texture", "no model was built")
        return
    texture_model(job_dir, stage_config(TextureConfig, settings, "texture"), capture_dir=job_dir / "capture")


def validate_stage(job_dir: Path, settings: StageSettings) -> None:
    """Compares the model with the ground truth where the capture has one (simulated rig)."""
    from pipeline.validate import ValidateConfig, validate

    ref = job_dir / "capture" / "truth" / "mesh.ply"
    if not ref.is_file():
        skip_stage(job_dir, "validate", "the capture has no ground truth")
        return
    if not (job_dir / "model" / "model.stl").is_file():
        skip_stage(job_dir, "validate", "no model was built")
        return
    validate(job_dir, ref, stage_config(ValidateConfig, settings, "validate"))


#: The stages of every job, in order: the one list to extend when a stage is added.
#: ``remodel``: the stages re-run when the operator overrides the archetype (from the first
#: of them) or only the parameters (from the last).
STAGES: list[Stage] = [
    Stage("capture", "capturing", capture_stage, options=False),
    Stage("reconstruct", "reconstructing", reconstruct_stage, config="pipeline.reconstruct:ReconstructConfig"),
    Stage("views", "reconstructing", views_stage, config="pipeline.views:ViewsConfig"),
    Stage("classify", "classifying", classify_stage, config="pipeline.classify:ClassifyConfig"),
    Stage("measure", "measuring", measure_stage, remodel=True, config="pipeline.measure:MeasureConfig"),
    Stage("model", "modeling", model_stage, remodel=True, config="pipeline.model:ModelConfig"),
    Stage("texture", "modeling", texture_stage, config="pipeline.texture:TextureConfig"),
    Stage("validate", "modeling", validate_stage, config="pipeline.validate:ValidateConfig"),
]
