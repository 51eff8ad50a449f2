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
"""
from __future__ import annotations

import json
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Union

from pipeline.errors import PipelineError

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
    import traceback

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


def _config(cls, settings: StageSettings, name: str):
    from pipeline.errors import ConfigError
    from station.errors import SettingsError

    try:
        return cls.from_options(stage_options(settings, name), f"[pipeline.{name}]")
    except ConfigError as exc:
        raise SettingsError(str(exc)) from None


def check_pipeline(pipeline: dict[str, Any] | None, stages: list[Stage] | None = None) -> dict[str, Any]:
    """Every ``[pipeline.<stage>]`` table checked against its stage's config (`Stage.config`; the
    stages default to `STAGES`): a table of no stage, an unknown option, a wrong type or a value
    out of range is a `SettingsError` naming it, when the settings load, not in a worker.
    Returns stage name -> its config."""
    import importlib

    from station.errors import SettingsError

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
            out[st.name] = _config(getattr(importlib.import_module(mod), cls), PipelineOptions(pipeline), st.name)
    return out


# ---------------------------------------------------------------------- one run of a stage
#: The private folder of one run of a stage: ``.<stage>.tmp-g<generation>-<random>/``.
_RUN_NAME = re.compile(r"^\.(?P<stage>.+)\.tmp-g(?P<gen>\d+)-[^-]+$")
RUN_OWNER = ".owner.json"


def open_run(job_dir: Path, name: str, generation: int, owner: dict[str, Any] | None = None) -> Path:
    """A new private folder for one run of stage ``name`` by the job's owner of ``generation``
    (``job_dir/.<name>.tmp-g<generation>-<random>/``, with ``owner``: its pid, host and boot
    id, in ``.owner.json``), holding a link to each entry of the job folder except the stage's
    own: the stage reads the job through it and writes its outputs into it, where no other run
    can touch them."""
    import os
    import tempfile

    job_dir = Path(job_dir)
    job_dir.mkdir(parents=True, exist_ok=True)
    run = Path(tempfile.mkdtemp(prefix=f".{name}.tmp-g{generation}-", dir=job_dir))
    if owner:
        (run / RUN_OWNER).write_text(json.dumps(owner))
    for p in job_dir.iterdir():
        if not p.name.startswith(".") and p.name != name:
            os.symlink(os.path.join("..", p.name), run / p.name, target_is_directory=p.is_dir())
    return run


def commit_run(run: Path, job_dir: Path, name: str, fence: Callable[[], None], failed: bool = False) -> list[str]:
    """Move what a run of stage ``name`` wrote into the job folder; returns the names moved.

    ``fence`` is called first and must raise when this run may no longer commit (its worker
    lost the job); nothing is moved then. A finished run moves every new entry (the stage's
    folder, a report.json it wrote); a ``failed`` one only what the stage keeps of a failure
    (a ``capture-failed-<n>/``), never the stage's folder. An entry replaces the one of that
    name (a folder by renames: the old one is moved aside, then removed). The paths into the
    run folder that the stage recorded in its JSON files are written as paths into the job
    folder."""
    import os
    import shutil

    run, job_dir = Path(run), Path(job_dir)
    new = [p for p in sorted(run.iterdir()) if not p.name.startswith(".") and not p.is_symlink()
           and not (failed and p.name == name)]
    if not new:
        return []
    fence()
    for p in new:
        if p.is_dir():
            _unrun_paths(p, run, job_dir)
        dest = job_dir / p.name
        old = None
        if (dest.exists() or dest.is_symlink()) and (p.is_dir() or dest.is_dir()):
            old = job_dir / f".{p.name}.old-{os.getpid()}-{time.time_ns()}"
            os.replace(dest, old)
        os.replace(p, dest)
        if old is not None:
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old, ignore_errors=True)
            else:
                old.unlink(missing_ok=True)
    return [p.name for p in new]


def _unrun_paths(folder: Path, run: Path, job_dir: Path) -> None:
    from pipeline.stage import write_json

    a, b = json.dumps(str(run))[1:-1], json.dumps(str(job_dir))[1:-1]
    for f in folder.glob("*.json"):
        try:
            text = f.read_text()
        except (OSError, UnicodeDecodeError):
            continue
        if a in text:
            try:
                write_json(f, json.loads(text.replace(a, b)))
            except ValueError:
                continue


def drop_run(run: Path | None) -> None:
    """Remove a run's folder (after its commit, or a run whose result is dropped)."""
    import shutil

    if run is not None:
        shutil.rmtree(run, ignore_errors=True)


def clear_leftovers(job_dir: Path, names: list[str], generation: int, idle_s: float) -> list[str]:
    """Remove what runs killed mid-way left in the job folder; returns the names removed.

    The run folders of earlier owners (generation below ``generation``) whose process is known
    gone (`station.db.owner_gone`) or that nobody touched for ``idle_s`` (a live run's folder
    is touched by its worker's heartbeat: the folder of a stale worker still running is not
    pulled from under it); and, for the stages of ``names``, the temporary folders from before
    run folders (``.<name>.tmp-<random>``, ``.<name>.old-*`` of an interrupted commit)."""
    import shutil

    from station.db import owner_gone

    job_dir = Path(job_dir)
    gone = []
    for p in job_dir.glob(".*.tmp-*"):
        m = _RUN_NAME.match(p.name)
        if m is None:
            continue
        if int(m["gen"]) >= generation:
            continue
        o = read_doc(p / RUN_OWNER)
        try:
            idle = time.time() - p.lstat().st_mtime
        except OSError:
            continue
        if idle > idle_s or owner_gone(o.get("pid"), o.get("host"), o.get("boot")):
            shutil.rmtree(p, ignore_errors=True)
            gone.append(p.name)
    for name in names:
        for p in list(job_dir.glob(f".{name}.tmp-*")) + list(job_dir.glob(f".{name}.old-*")):
            if _RUN_NAME.match(p.name) is None:
                shutil.rmtree(p, ignore_errors=True)
                gone.append(p.name)
    return gone


# ---------------------------------------------------------------------- pipeline stages
def capture_stage(job_dir: Path, settings: "Settings") -> None:
    """Takes the capture on the rig (see `station.rig`); run by the capture worker."""
    from station.rig import capture_job

    capture_job(job_dir, settings)


def reconstruct_stage(job_dir: Path, settings: StageSettings) -> None:
    from pipeline.reconstruct import ReconstructConfig, reconstruct

    reconstruct(job_dir / "capture", job_dir, _config(ReconstructConfig, settings, "reconstruct"))


def views_stage(job_dir: Path, settings: StageSettings) -> None:
    from pipeline.views import ViewsConfig, make_views

    make_views(job_dir, _config(ViewsConfig, settings, "views"), capture_dir=job_dir / "capture")


def classify_stage(job_dir: Path, settings: StageSettings) -> None:
    from pipeline.classify import ClassifyConfig, classify

    classify(job_dir, _config(ClassifyConfig, settings, "classify"))


def overrides(job_dir: Path) -> dict[str, Any]:
    """The operator's overrides of the job (``overrides.json``: archetype, parameters)."""
    return read_doc(Path(job_dir) / "overrides.json")


def skip_stage(job_dir: Path, name: str, reason: str, **results: Any) -> None:
    """Finish stage ``name`` without outputs (e.g. a product that is not catalogable)."""
    from pipeline.stage import open_stage

    with open_stage(job_dir, name, inputs={}, config=None) as st:
        st.results.update({"skipped": reason, **results})
        st.warn(f"skipped: {reason}")


def _results(job_dir: Path, name: str) -> dict[str, Any]:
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
    measure_views(job_dir, code, _config(MeasureConfig, settings, "measure"), candidates=candidates,
                  confidence=confidence)


def applicable_overrides(job_dir: Path, doc: dict[str, Any]) -> tuple[dict[str, float], list[str]]:
    """The operator's parameters (``overrides.json``) that apply to the measurements ``doc``:
    (name -> value, what was left out and why). A parameter the measured archetype does not
    have (the overrides were given for another one) or a value that is not a finite number is
    left out, with a warning: the model is never built from it, and the job never fails on it."""
    given = overrides(job_dir).get("parameters") or {}
    known = doc.get("parameters") or {}
    code = doc.get("archetype")
    params: dict[str, float] = {}
    dropped: list[str] = []
    for k, v in (given.items() if isinstance(given, dict) else ()):
        if k not in known:
            dropped.append(f"the operator's {k} = {v!r} is not a parameter of archetype {code}: not applied")
        elif isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            dropped.append(f"the operator's {k} = {v!r} is not a finite number: not applied")
        else:
            params[k] = float(v)
    return params, dropped


def _amend_stage(stage_dir: Path, results: dict[str, Any], warnings: list[str]) -> None:
    """Add ``results`` and ``warnings`` to a finished stage's ``stage.json``."""
    from pipeline.stage import write_json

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
    cfg = _config(ModelConfig, settings, "model")
    doc = read_doc(job_dir / "measure" / "measurements.json")
    params, dropped = applicable_overrides(job_dir, doc)
    build_model(job_dir, cfg, parameters=params or None)
    _amend_stage(job_dir / "model", {"needs_review": True} if dropped else {}, dropped)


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
    validate(job_dir, ref, _config(ValidateConfig, settings, "validate"))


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
    Stage("validate", "modeling", validate_stage, config="pipeline.validate:ValidateConfig"),
]


def load_stages(spec: str) -> list[Stage]:
    """The stage list named by ``module:attribute`` (the ``stages`` setting)."""
    import importlib

    from station.errors import SettingsError

    mod, _, attr = spec.partition(":")
    try:
        stages = getattr(importlib.import_module(mod), attr or "STAGES")
    except (ImportError, AttributeError) as exc:
        raise SettingsError(f"stages {spec!r}: cannot load it ({exc}); expected module:attribute") from None
    stages = list(stages)
    if not stages or stages[0].name != "capture":
        raise SettingsError(f"stages {spec!r}: the first stage must be 'capture'")
    return stages


# ---------------------------------------------------------------------- report
def read_doc(path: Path) -> dict[str, Any]:
    """The JSON object in ``path``; {} when it is missing, unreadable or not an object."""
    try:
        doc = json.loads(path.read_text())
        return doc if isinstance(doc, dict) else {}
    except (OSError, ValueError):
        return {}


def measured_overlays(job_dir: Path) -> dict[str, list[dict[str, Any]]]:
    """The measured dimensions drawn on the orthographic views, in view pixels.

    From ``measure/measurements.json`` (parameter, view, value, height ``z_mm`` above the
    product's base) and ``views/views.json`` (each view's ``origin_mm``, ``right``,
    ``mm_per_px``) with the base taken from the view's silhouette: the height as a vertical
    line on the product axis, each width or depth at its height as a horizontal line centred
    on the axis. Returns view name -> list of ``{"type": "line", x0, y0, x1, y1, label}``.
    """
    import cv2
    import numpy as np

    job_dir = Path(job_dir)
    meas = read_doc(job_dir / "measure" / "measurements.json")
    views = (read_doc(job_dir / "views" / "views.json").get("views") or {})
    out: dict[str, list[dict[str, Any]]] = {}
    base: dict[str, float | None] = {}
    for m in meas.get("measurements") or []:
        name = m.get("view") or ""
        v = views.get(name)
        if not v or m.get("unit") != "mm" or not isinstance(m.get("value"), (int, float)):
            continue
        if name not in base:
            sil = cv2.imread(str(job_dir / "views" / v.get("silhouette", f"silhouette_{name}.png")), cv2.IMREAD_GRAYSCALE)
            rows = np.nonzero(sil.any(axis=1))[0] if sil is not None else []
            base[name] = float(rows[-1]) if len(rows) else None
        if base[name] is None:
            continue
        px = float(v["mm_per_px"])
        axis = float(-np.asarray(v["origin_mm"], float) @ np.asarray(v["right"], float)) / px   # column of x = y = 0
        val = float(m["value"])
        if m["name"] == "height":
            line = (axis, base[name], axis, base[name] - val / px)
        elif m.get("z_mm") is not None:
            row = base[name] - float(m["z_mm"]) / px
            line = (axis - val / px / 2, row, axis + val / px / 2, row)
        else:
            continue
        x0, y0, x1, y1 = (round(c, 1) for c in line)
        out.setdefault(name, []).append({"type": "line", "x0": x0, "y0": y0, "x1": x1, "y1": y1,
                                         "label": f"{m['name']} {val:.1f}"})
    return out


def _archetype_name(code: str | None) -> str | None:
    if not code:
        return "not catalogable" if code is None else None
    try:
        import catalog

        return catalog.get(code).name
    except Exception:  # noqa: BLE001 - a code the catalog does not know has no name
        return None


def _choice_probabilities(fits: list[dict[str, Any]], config: dict[str, Any] | None) -> list[float | None]:
    """Each measured candidate's calibrated choice probability (`pipeline.measure.choice_probability`,
    under the measure stage's recorded config); None where there is none (the hand-weighted
    choice, a measure stage that recorded no config)."""
    if not config:
        return [None] * len(fits)
    try:
        import dataclasses

        from pipeline.measure import MeasureConfig, choice_probability

        names = {f.name for f in dataclasses.fields(MeasureConfig)}
        cfg = MeasureConfig(**{k: v for k, v in (config or {}).items() if k in names})
        out = []
        for i, f in enumerate(fits):
            pk = choice_probability(fits, i, cfg) if "rms_mm" in f and not f.get("error") else None
            out.append(None if pk is None else round(float(pk), 4))
        return out
    except Exception:  # noqa: BLE001 - the probabilities are an aid, never a reason to lose the report
        return [None] * len(fits)


def _candidates(report: dict[str, Any], classified: list[dict[str, Any]], measure: dict[str, Any],
                ov: dict[str, Any]) -> tuple[list[dict[str, Any]], dict[str, Any] | None]:
    """The candidate archetypes (the classifier's and those the measurement fitted), each with its
    catalog name, classifier probability ``p``, fit residual ``rms_mm`` (mm RMS), calibrated
    ``choice_p`` and ``chosen``; and the choice: ``{"archetype", "name", "by", "reason"}``."""
    res, cfg = measure.get("results") or {}, measure.get("config") or {}
    fits = [f for f in res.get("candidates") or [] if isinstance(f, dict)]
    chosen = report.get("archetype")
    rows: dict[Any, dict[str, Any]] = {}
    for c in classified:
        if not isinstance(c, dict):
            continue
        code = c.get("archetype", c.get("code"))
        p = c.get("p", c.get("score"))
        rows.setdefault(code, {"archetype": code, "name": _archetype_name(code), "p": p, "rms_mm": None,
                               "choice_p": None, "classifier_rank": len(rows) + 1})
    for f, cp in zip(fits, _choice_probabilities(fits, cfg)):
        code = f.get("archetype")
        row = rows.setdefault(code, {"archetype": code, "name": _archetype_name(code), "p": f.get("p"),
                                     "rms_mm": None, "choice_p": None, "classifier_rank": None})
        row.update({"rms_mm": f.get("rms_mm"), "profile_rms_mm": f.get("profile_rms_mm"),
                    "top_rms_mm": f.get("top_rms_mm"), "out_of_range": f.get("out_of_range"), "choice_p": cp})
        for k in ("skipped", "error"):
            if f.get(k):
                row[k] = f[k]
    if chosen and not fits and isinstance(res.get("rms_mm"), (int, float)) and chosen == res.get("archetype"):
        rows.setdefault(chosen, {"archetype": chosen, "name": _archetype_name(chosen), "p": None,
                                 "choice_p": None, "classifier_rank": None})["rms_mm"] = res["rms_mm"]
    if chosen and chosen not in rows:
        rows[chosen] = {"archetype": chosen, "name": _archetype_name(chosen), "p": None, "rms_mm": None,
                        "choice_p": None, "classifier_rank": None}
    if chosen and isinstance(res.get("choice_p"), (int, float)) and res.get("chosen") == chosen:
        rows[chosen]["choice_p"] = res["choice_p"]      # what the measure stage decided with
    out = list(rows.values())
    for r in out:
        r["chosen"] = bool(chosen) and r["archetype"] == chosen
    if not chosen:
        return out, None
    first = next((r for r in out if r.get("classifier_rank") == 1), None)
    row = rows[chosen]

    def mm(r: dict[str, Any] | None) -> str:
        v = (r or {}).get("rms_mm")
        return f"{v:.3f} mm RMS" if isinstance(v, (int, float)) else "not measurable"

    model_code = ((report.get("stages") or {}).get("model") or {}).get("results", {}).get("archetype")
    if ov.get("archetype") == chosen:
        by, reason = "operator", "set by the operator"
    elif res.get("archetype") and model_code and model_code == chosen and res["archetype"] != chosen:
        by, reason = "model", (f"the measured archetype {res['archetype']} could not be built: the model was built "
                               f"as the next candidate")
    elif first is not None and first["archetype"] != chosen and fits:
        by = "measurement"
        reason = (res.get("choice_reason") if res.get("chosen") == chosen and res.get("choice_reason") else
                  f"kept by the measurement over the classifier's first choice {first['archetype']} "
                  f"({mm(row)} against {mm(first)})")
    elif first is not None and first["archetype"] == chosen:
        by = "classifier"
        reason = "the classifier's first choice" + (f", confirmed by the fit ({mm(row)})" if len(fits) > 1 else "")
    else:
        by, reason = "measurement", "the archetype the measurement kept"
    if isinstance(row.get("choice_p"), (int, float)):
        reason += f"; calibrated choice probability {row['choice_p']:.2f}"
    return out, {"archetype": chosen, "name": row.get("name"), "by": by, "reason": reason}


def _review_notes(job_dir: Path, stages: list[Stage], report: dict[str, Any]) -> list[dict[str, str]]:
    """Why the job needs review, in plain words: ``[{"stage", "text"}]`` from the stages that
    flag it (their warnings), a product that is not catalogable and the error."""
    notes: list[dict[str, str]] = []
    for st in stages:
        doc = read_doc(job_dir / st.name / "stage.json")
        res = doc.get("results") or {}
        if not res.get("needs_review"):
            continue
        warnings = [w for w in doc.get("warnings") or [] if isinstance(w, str)]
        conf = res.get("confidence")
        if st.name == "classify" and isinstance(conf, dict) and conf:
            thr = (doc.get("config") or {}).get("threshold")
            text = "the classifier is not sure of the product's archetype: confidence " + ", ".join(
                f"{k} {float(v):.2f}" for k, v in conf.items() if isinstance(v, (int, float)))
            notes.append({"stage": st.name, "text": text + (f" (it needs {thr:g})" if isinstance(thr, (int, float)) else "")})
            warnings = [w for w in warnings if not w.startswith("confidence below")]
        notes += [{"stage": st.name, "text": w} for w in warnings]
        if not warnings and st.name != "classify":
            notes.append({"stage": st.name, "text": f"the {st.name} stage asks for a review"})
    if report.get("catalogable") is False and not report.get("closest_archetype"):
        notes.append({"stage": "classify", "text": "the product is not catalogable: no archetype of the catalog "
                                                   "fits it, so no model was built"})
    return notes


def compose_report(job_dir: Path, stages: list[Stage], job: dict[str, Any] | None = None,
                   error: dict[str, Any] | None = None) -> dict[str, Any]:
    """``report.json`` of a job whose stages have finished, or of one where a stage failed:
    ``error`` (``{"stage", "type", "message"}``) is then the report's ``error``, the job needs
    review with that stage as its reason, and ``failed_stage`` names it.

    A stage that writes ``report.json`` itself wins; otherwise the report gathers the
    ``results`` of every stage's ``stage.json`` (keys ``catalogable``, ``archetype``,
    ``rotational``, ``confidence``, ``candidates``, ``parameters``, ``pose_in_rig``, ``mesh``,
    ``outputs``: only files that exist), the timings and the warnings, and says:

    - ``parameters``: what the model was built from, ``parameter_sources`` where each value
      came from (``measured``; ``operator``, from ``overrides.json``; ``adjusted``, brought into
      the catalog's ranges by the model builder), ``measured_parameters`` what was measured and
      ``overrides`` the operator's overrides;
    - ``candidates``: the archetypes considered (`_candidates`: name, classifier probability,
      fit residual, calibrated choice probability, ``chosen``) and ``choice``: why the chosen one;
    - ``review_notes``: why the job needs review, in plain words (`_review_notes`).
    """
    job_dir = Path(job_dir)
    report: dict[str, Any] = {"catalogable": None, "archetype": None, "rotational": None, "confidence": {},
                              "candidates": [], "parameters": {}, "pose_in_rig": None, "outputs": {},
                              "mesh": None, "timings_s": {}, "warnings": [], "stages": {},
                              "needs_review": False, "review_reasons": []}
    total = 0.0
    classified: list[dict[str, Any]] = []
    measure_doc: dict[str, Any] = {}
    for st in stages:
        doc = read_doc(job_dir / st.name / "stage.json")
        if not doc:
            continue
        res = doc.get("results") or {}
        for key in ("catalogable", "archetype", "rotational", "pose_in_rig", "mesh"):
            if res.get(key) is not None:
                report[key] = res[key]
        for key in ("confidence", "parameters"):
            if isinstance(res.get(key), dict):
                report[key].update(res[key])
            elif isinstance(res.get(key), (int, float)):
                report[key][st.name] = res[key]
        if st.name == "measure":
            measure_doc = doc
        elif res.get("candidates"):
            classified = res["candidates"]
        if res.get("needs_review"):
            report["needs_review"] = True
            report["review_reasons"].append(st.name)
        for key, rel in (doc.get("outputs") or {}).items():
            if isinstance(rel, str) and key in ("step", "glb", "obj", "stl") and (job_dir / st.name / rel).is_file():
                report["outputs"][key] = f"{st.name}/{rel}"
        t = float((doc.get("timings_s") or {}).get("total", 0.0))
        report["timings_s"][st.name] = t
        total += t
        report["warnings"] += [f"{st.name}: {w}" for w in doc.get("warnings") or []]
        report["stages"][st.name] = {"results": res, "outputs": doc.get("outputs") or {}}
    if report["catalogable"] is False:
        # the measure stage found that no archetype fits: none is the product's, the closest is named
        closest = ((report["stages"].get("measure") or {}).get("results") or {}).get("closest_archetype")
        report["archetype"] = None
        if closest:
            report["closest_archetype"] = closest
    cls = read_doc(job_dir / "classify" / "classification.json")
    if cls.get("candidates"):
        classified = cls["candidates"]
    # what the model was built from: the measured values (those of the candidate the model
    # stage fell back to, where it did), the operator's where given
    ov = overrides(job_dir)
    measured = dict(report["parameters"])
    model_res = ((report["stages"].get("model") or {}).get("results") or {})
    applied = model_res.get("operator_parameters")
    if not isinstance(applied, dict):   # a model stage that does not say: the overrides it can take
        given = ov.get("parameters") if isinstance(ov.get("parameters"), dict) else {}
        same = not ov.get("archetype") or ov.get("archetype") == report["archetype"]
        applied = {k: v for k, v in given.items() if same and (not measured or k in measured)
                   and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)}
    params = {**measured, **applied}
    sources = {k: "operator" if k in applied else "measured" for k in params}
    built = read_doc(job_dir / "model" / "model.json")
    built_params = built.get("parameters") if isinstance(built.get("parameters"), dict) else {}
    if built:
        report["model_from"] = "profile" if "profile_points" in built_params else "parameters"
    if report.get("model_from") == "parameters" and built.get("archetype") == report["archetype"]:
        for k, v in built_params.items():
            if k in params and isinstance(v, (int, float)) and isinstance(params[k], (int, float)) \
                    and abs(float(v) - float(params[k])) > 1e-6 * max(1.0, abs(float(v))):
                params[k], sources[k] = v, "adjusted"
    report["parameters"] = params
    report["parameter_sources"] = sources
    report["measured_parameters"] = measured
    report["overrides"] = {k: ov[k] for k in ("archetype", "parameters", "updated_utc") if k in ov} or None
    if report["overrides"] and isinstance(report["overrides"].get("parameters"), dict):
        # as they are, but standard JSON: a value that is not a finite number is shown as text
        report["overrides"]["parameters"] = {k: v if not isinstance(v, float) or math.isfinite(v) else str(v)
                                             for k, v in report["overrides"]["parameters"].items()}
    report["candidates"], report["choice"] = _candidates(report, classified, measure_doc, ov)
    val = read_doc(job_dir / "validate" / "validation.json")
    if val:
        report["validation"] = {k: v for k, v in val.items() if isinstance(v, (int, float, str))}
    if (job_dir / "views" / "views.json").is_file():
        report["outputs"]["views"] = "views"
        report["overlays"] = measured_overlays(job_dir)
    report["timings_s"]["total"] = round(total, 4)
    own = read_doc(job_dir / "report.json")
    if own and own.get("written_by") != "station":
        return own
    report["review_notes"] = _review_notes(job_dir, stages, report)
    if error is not None:
        report["error"] = error
        report["failed_stage"] = error.get("stage")
        report["needs_review"] = True
        if error.get("stage") not in report["review_reasons"]:
            report["review_reasons"].append(error.get("stage"))
        report["review_notes"].append({"stage": str(error.get("stage")),
                                       "text": f"the {error.get('stage')} stage failed: {error.get('message')}"})
    report["written_by"] = "station"
    report["written_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    if job:
        report["job"] = {k: job.get(k) for k in ("id", "sku", "name", "source")}
    return report
