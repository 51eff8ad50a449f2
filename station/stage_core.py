"""What every stage is made of: the `Stage` record, the settings a stage takes
(`PipelineOptions`, `stage_options`, `stage_config`), whether a stage is finished in a job
folder (`finished`, `first_unfinished`), the stage list named by the ``stages`` setting
(`load_stages`), and a stage's failure as the job's reason (`stage_failure`, written with
the paths into the job folder relative to it: `relative_paths`). Re-exported by
`station.stages`.
"""
from __future__ import annotations

import importlib
import json
import re
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Union

from pipeline.errors import StageConfigError, PipelineError
from station.errors import SettingsError

if TYPE_CHECKING:
    from station.config import Settings


@dataclass(frozen=True)
class PipelineOptions:
    """The settings a processing stage reads: the ``[pipeline.<stage>]`` tables (stage name ->
    its options, checked by the stage's config class). `station.config.Settings` carries the
    same ``pipeline`` attribute, so the service passes its settings; `station process`, the
    benchmarks and `check_pipeline` pass these."""

    pipeline: dict[str, dict[str, Any]] = field(default_factory=dict)


#: What a stage function takes as its settings: the service's, or the pipeline's options alone
#: (the capture stage needs the service's: the rig and the data folder).
StageSettings = Union["Settings", PipelineOptions]
StageFn = Callable[[Path, Any], None]

#: Packages whose errors are the station's own: their message is the reason, no traceback.
OWN_PACKAGES = ("pipeline", "catalog", "station", "sim", "drivers")


@dataclass(frozen=True)
class Stage:
    """One step of a job: its folder name, the job state while it runs, and its function."""

    name: str
    state: str
    run: StageFn
    remodel: bool = False    # re-run from here when the operator overrides archetype/parameters
    config: str | None = None
    """``module:Class`` of the options of its ``[pipeline.<name>]`` table (a `StageConfig`),
    checked when the settings load (`check_pipeline`); None: the stage takes none we check."""
    options: bool = True
    """False: the stage takes no options at all, so a ``[pipeline.<name>]`` table is refused."""


class StageFailure(PipelineError):
    """A stage failed on this product with an error that is not one of the pipeline's own (a
    fault in a library, say): its type and message, and the stage, as the job's reason."""

    def __init__(self, stage: str, message: str, record: dict[str, Any]):
        super().__init__(message)
        self.stage = stage
        self.record = record


#: An absolute path into a job folder (``<data_dir>/jobs/<6 digits>``, then maybe a path in it).
_JOB_PATH = re.compile(r"(?<![\w.~/])/(?:[^\s'\"()\[\]{}<>,;:/]+/)*?jobs/\d{6}(?=[/\s'\"()\[\]{}<>,;:]|\.(?:\s|$)|$)"
                       r"((?:/[^\s'\"()\[\]{}<>,;:]*)?)")


def relative_paths(text: str) -> str:
    """``text`` with the absolute paths into a job folder written relative to it (a reason shown
    to the operator names ``measure/measurements.json``, not where the server keeps it, nor the
    private folder a stage ran in); the job folder itself reads "the job folder"."""
    def rel(m: re.Match) -> str:
        rest = re.sub(r"^\.[^/]+\.tmp-[^/]*(/|$)", "", m.group(1).strip("/"))   # a stage's run folder in it
        stripped = rest.rstrip(".")
        return (stripped or "the job folder") + rest[len(stripped):]

    return _JOB_PATH.sub(rel, text or "")


def stage_failure(stage: str, exc: BaseException) -> StageFailure:
    """The report's ``error`` record of stage ``stage`` failing with ``exc``, as a StageFailure:
    ``{"stage", "type", "message"}`` and, for an error that is not the pipeline's own, the
    innermost frames of its traceback (for the developers; never shown as the reason)."""
    own = exc.__class__.__module__.split(".")[0] in OWN_PACKAGES
    message = relative_paths(str(exc)) or type(exc).__name__
    if not own:
        message = f"{type(exc).__name__}: {message}"
    record: dict[str, Any] = {"stage": stage, "type": type(exc).__name__, "message": message}
    if not own:
        record["traceback"] = traceback.format_exception(type(exc), exc, exc.__traceback__, limit=-6)
    return StageFailure(stage, f"{stage}: {message}", record)


def finished(job_dir: Path, name: str) -> bool:
    """Whether ``job_dir/name`` holds a complete ``stage.json`` of that stage."""
    p = Path(job_dir) / name / "stage.json"
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("stage") == name and "timings_s" in doc


def first_unfinished(job_dir: Path, stages: list[Stage]) -> str | None:
    """The name of the first stage of ``stages`` not finished in ``job_dir`` (None: all are)."""
    for st in stages:
        if not finished(job_dir, st.name):
            return st.name
    return None


def stage_options(settings: StageSettings, name: str) -> dict[str, Any]:
    """The options of ``[pipeline.<name>]`` in ``settings`` ({} where none are given)."""
    return dict((getattr(settings, "pipeline", None) or {}).get(name, {}))


def stage_config(cls, settings: StageSettings, name: str):
    """The options of ``[pipeline.<name>]`` in ``settings`` as ``cls`` (the stage's `StageConfig`);
    a wrong option is a `SettingsError` naming the table."""
    try:
        return cls.from_options(stage_options(settings, name), f"[pipeline.{name}]")
    except StageConfigError as exc:
        raise SettingsError(str(exc)) from None


def load_stages(spec: str) -> list[Stage]:
    """The stage list named by ``module:attribute`` (the ``stages`` setting)."""
    mod, _, attr = spec.partition(":")
    try:
        stages = getattr(importlib.import_module(mod), attr or "STAGES")
    except (ImportError, AttributeError) as exc:
        raise SettingsError(f"stages {spec!r}: cannot load it ({exc}); expected module:attribute") from None
    stages = list(stages)
    if not stages or stages[0].name != "capture":
        raise SettingsError(f"stages {spec!r}: the first stage must be 'capture'")
    return stages


def read_doc(path: Path) -> dict[str, Any]:
    """The JSON object in ``path``; {} when it is missing, unreadable or not an object."""
    try:
        doc = json.loads(path.read_text())
        return doc if isinstance(doc, dict) else {}
    except (OSError, ValueError):
        return {}
