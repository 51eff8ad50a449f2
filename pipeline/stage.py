"""Helpers shared by every pipeline stage.

A stage is a function of typed inputs (paths and a config dataclass) to outputs written
under the job folder, with a ``stage.json`` beside them holding the inputs, the config,
the timings, the warnings and the tuning constants of the stage's package that were in use
(docs/architecture.md, The stage contract). A stage never leaves a half-written folder:
it writes into a temporary sibling folder and renames it into place when it finishes.

    with open_stage(job_dir, "reconstruct", inputs={"capture": str(capture)}, config=cfg) as st:
        ...write files under st.dir...
        st.warn("camera c03 moved")
        st.timings["carve"] = 1.2
        st.outputs["mesh"] = "mesh.ply"
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import re
import shutil
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from pipeline.errors import StageConfigError, StageInputError

STAGE_FILE = "stage.json"
STAGE_FORMAT_VERSION = 1


def option(default: Any, help: str, **kwargs: Any) -> Any:
    """A config dataclass field with its documentation (``help``) in the field metadata."""
    return field(default=default, metadata={"help": help, **kwargs})


@dataclass
class StageConfig:
    """Base of every stage configuration: a dataclass whose every field has a ``help``."""

    def validate(self) -> None:
        """Raise `StageConfigError` naming the field when a value is out of range."""
        for f in dataclasses.fields(self):
            lo, hi = f.metadata.get("min"), f.metadata.get("max")
            v = getattr(self, f.name)
            if lo is not None and v < lo or hi is not None and v > hi:
                raise StageConfigError(
                    f"{type(self).__name__}.{f.name} = {v!r} is out of range, expected "
                    f"[{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}]"
                )
            choices = f.metadata.get("choices")
            if choices is not None and v not in choices:
                raise StageConfigError(
                    f"{type(self).__name__}.{f.name} = {v!r} is not one of {', '.join(map(repr, choices))}"
                )

    @classmethod
    def from_options(cls, options: dict[str, Any] | None, where: str | None = None) -> "StageConfig":
        """The config of ``options`` (a TOML table: name -> value, nested tables for nested
        configs), checked: an unknown name, a value of the wrong type (an int is a float, a
        bool is not a number) or out of range raises `StageConfigError` naming ``where`` and the
        field, with the options there are."""
        where = where or cls.__name__
        fields = {f.name: f for f in dataclasses.fields(cls)}
        if options is None:
            options = {}
        if not isinstance(options, dict):
            raise StageConfigError(f"{where}: expected a table of options, got {type(options).__name__}")
        values: dict[str, Any] = {}
        for name, value in options.items():
            f = fields.get(name)
            if f is None:
                raise StageConfigError(f"{where}: unknown option {name!r}; the options are {', '.join(sorted(fields))}")
            default = f.default if f.default is not dataclasses.MISSING else (
                f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
            if isinstance(default, StageConfig):
                values[name] = type(default).from_options(value, f"{where}.{name}")
                continue
            values[name] = _checked(value, default, f"{where}.{name}")
        cfg = cls(**values)
        try:
            cfg.validate()
        except StageConfigError as exc:
            raise StageConfigError(f"{where}: {exc}") from None
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return _jsonable(dataclasses.asdict(self))

    @classmethod
    def field_help(cls) -> dict[str, str]:
        """Field name -> its documentation (for command-line help and stage.json readers)."""
        return {f.name: f.metadata.get("help", "") for f in dataclasses.fields(cls)}


def _checked(value: Any, default: Any, where: str) -> Any:
    """``value`` for a field whose default is ``default``, or StageConfigError when its type is not
    the field's (None defaults take anything)."""
    def bad(expected: str) -> StageConfigError:
        return StageConfigError(f"{where} = {value!r}: expected {expected}")

    if default is None:
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if isinstance(default, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad("a number")
        if isinstance(default, int) and not isinstance(value, int):
            raise bad("a whole number")
        return type(default)(value) if isinstance(default, float) else value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise bad("text")
        return value
    if isinstance(default, (list, tuple)):
        if not isinstance(value, (list, tuple)):
            raise bad("a list")
        return type(default)(value)
    return value


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` atomically (temporary file, then rename)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(_jsonable(obj), fh, indent=2)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@dataclass
class StageRun:
    """What a running stage collects; written to ``stage.json`` when it finishes."""

    name: str
    dir: Path
    """The temporary folder the stage writes into; renamed to ``job_dir/name`` at the end."""
    inputs: dict[str, Any]
    config: dict[str, Any]
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    outputs: dict[str, Any] = field(default_factory=dict)
    results: dict[str, Any] = field(default_factory=dict)

    def warn(self, message: str) -> None:
        self.warnings.append(message)

    @contextmanager
    def timed(self, key: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[key] = round(self.timings.get(key, 0.0) + time.perf_counter() - t0, 4)


_CONSTANT = re.compile(r"^[A-Z][A-Z0-9_]*$")
#: A tuning constant recorded in stage.json holds at most this many numbers.
MAX_CONSTANT_SIZE = 32


def _constant_value(v: Any) -> Any:
    """``v`` as JSON when it is a tuning value (a number, or a short tuple, list or array of
    numbers), else None."""
    if isinstance(v, bool) or v is None:
        return None
    if isinstance(v, (int, float, np.integer, np.floating)):
        return v.item() if isinstance(v, np.generic) else v
    if isinstance(v, np.ndarray) and v.dtype.kind in "if" and 0 < v.size <= MAX_CONSTANT_SIZE:
        return v.tolist()
    if isinstance(v, (tuple, list)) and 0 < len(v) <= MAX_CONSTANT_SIZE and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        return list(v)
    return None


def tuning_constants(package: str) -> dict[str, Any]:
    """The module-level tuning constants (UPPER_CASE numbers and short number sequences) of
    the modules of ``package`` loaded now, as ``{"module.NAME": value}``: what a stage's result
    depends on beyond its config, recorded so that two stage.json files tell whether they were
    made alike."""
    out: dict[str, Any] = {}
    for mod_name in sorted(m for m in list(sys.modules) if m == package or m.startswith(package + ".")):
        mod = sys.modules.get(mod_name)
        names = _assigned_names(getattr(mod, "__file__", None))
        for k, v in sorted(vars(mod).items()) if mod is not None else ():
            if k in names and _CONSTANT.match(k):
                val = _constant_value(v)
                if val is not None:
                    out[f"{mod_name}.{k}"] = val
    return out


@functools.lru_cache(maxsize=256)
def _assigned_names_at(path: str, stamp: int) -> frozenset[str]:
    try:
        text = Path(path).read_text()
    except OSError:
        return frozenset()
    return frozenset(re.findall(r"^([A-Z][A-Z0-9_]*)\s*(?::[^=\n]*)?=", text, flags=re.M))


def _assigned_names(path: str | None) -> frozenset[str]:
    """The names a module's own source assigns at its top level (not those it imports)."""
    if not path:
        return frozenset()
    try:
        return _assigned_names_at(path, Path(path).stat().st_mtime_ns)
    except OSError:
        return frozenset()


def _stage_package(config: StageConfig | None) -> str | None:
    """The package (``pipeline.<stage>``) whose modules a stage's config belongs to."""
    if config is None:
        return None
    parts = type(config).__module__.split(".")
    return ".".join(parts[:2]) if len(parts) >= 2 and parts[0] == "pipeline" else None


@contextmanager
def open_stage(job_dir: Path, name: str, inputs: dict[str, Any], config: StageConfig | None) -> Iterator[StageRun]:
    """Run a stage that writes ``job_dir/name``: atomically, with ``stage.json`` beside its outputs.

    On success the temporary folder replaces any earlier ``job_dir/name``; on any error it
    is removed and the earlier output (if any) stays as it was.
    """
    job_dir = Path(job_dir)
    job_dir.mkdir(parents=True, exist_ok=True)
    if config is not None:
        config.validate()
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.tmp-", dir=job_dir))
    run = StageRun(name=name, dir=tmp, inputs=dict(inputs), config=config.to_dict() if config else {})
    t0 = time.perf_counter()
    started = time.time()
    try:
        yield run
        run.timings["total"] = round(time.perf_counter() - t0, 4)
        package = _stage_package(config)
        write_json(
            tmp / STAGE_FILE,
            {
                "stage": name,
                "version": STAGE_FORMAT_VERSION,
                "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
                "inputs": run.inputs,
                "config": run.config,
                **({"constants": tuning_constants(package)} if package else {}),
                "outputs": run.outputs,
                "results": run.results,
                "timings_s": run.timings,
                "warnings": run.warnings,
            },
        )
        final = job_dir / name
        old = None
        if final.exists():
            old = job_dir / f".{name}.old-{os.getpid()}-{int(time.time() * 1e6)}"
            os.replace(final, old)
        os.replace(tmp, final)
        run.dir = final
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def read_stage(job_dir: Path, name: str) -> dict[str, Any]:
    """The ``stage.json`` of a finished stage; `StageInputError` when the stage has not run."""
    path = Path(job_dir) / name / STAGE_FILE
    if not path.is_file():
        raise StageInputError(f"stage '{name}' has not finished in {job_dir}: {path} is missing (run it first)")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise StageInputError(f"{path} is not readable JSON: {exc}") from exc
