"""The modeling stage: the archetype builder turns the measured parameters into the model
(paper, section 3.5).

    from pipeline.model import ModelConfig, build_model
    result = build_model(Path("job"))    # reads job/measure/ (and job/views/), writes job/model/
    result = build_model(Path("job"), parameters={"height": 150.0})   # that value for the measured one

Outputs under ``job/model/``: ``model.step`` (mm, Z up, product frame), ``model.glb`` (glTF:
metres, Y up), ``model.stl`` (mm), ``model.obj`` (quad-dominant, mm), ``params.json``,
level-of-detail GLBs ``model_lod<N>.glb`` (at most N triangles each, libigl edge-collapse
decimation), ``model.json`` (archetype, parameters, rotational, ``pose_in_rig`` 4x4 from
product to rig frame, mesh counts, outputs) and ``stage.json``. ``pose_in_rig`` is the views'
product frame moved by the measured offset of the silhouettes' centre lines (the model's axis
is the product's).

Rotational products are revolved from their measured (radius, z) profile (`catalog.revolve`);
the others are built by their archetype's builder. A length outside its catalog range (reported
by the measurement) is built as measured, so the model keeps the product's size; any other
parameter outside its range or a constraint (or every one, where the builder cannot make the
measured sizes) is brought to the nearest valid value for the build. Either is written as a
warning: never silently.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from catalog.model import GLTF_FROM_PRODUCT  # glTF: metres, Y up
from pipeline.errors import ConfigError, PipelineError, StageInputError
from pipeline.stage import StageConfig, open_stage, option, read_stage, write_json

__all__ = ["ModelConfig", "ModelError", "build_model", "model_from_measurements", "model_with_fallbacks", "lod_meshes",
           "write_glb"]

STAGE = "model"


class ModelError(PipelineError):
    """The model cannot be built from the measurements."""


@dataclass
class ModelConfig(StageConfig):
    """Settings of the modeling stage."""

    lods: tuple = option((5000, 2000, 500), "Triangle budgets of the level-of-detail GLBs (whole numbers of at least 12, at most 8 of them).")
    step: bool = option(True, "Also write model.step (needs the CAD kernel: a few seconds).")

    def validate(self) -> None:
        super().validate()
        lods = self.lods
        if (not isinstance(lods, (tuple, list)) or len(lods) > 8
                or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 12 for n in lods)):
            raise ConfigError(f"ModelConfig.lods = {lods!r}: expected at most 8 whole triangle budgets of at least 12")


def _nearest_valid(arch, params: dict[str, float], free_sizes: bool = False) -> tuple[dict[str, float], list[str]]:
    """Parameters brought into their ranges and constraints (in declaration order), and what
    changed. With ``free_sizes``, a length outside its range alone is kept as measured (noted):
    the catalog's size range is not a condition of the shape, and a model at the range's end
    would be the wrong size."""
    from catalog.params import is_size

    out = dict(params)
    notes = []
    for p in arch.params:
        v = out[p.name]
        free = free_sizes and is_size(p) and v > 0
        lo, hi = (0.0, np.inf) if free else (p.min, p.max)
        if p.lo is not None:
            lo = max(lo, p.lo.fn(out))
        if p.hi is not None:
            hi = min(hi, p.hi.fn(out))
        w = min(max(v, lo), hi) if lo <= hi else lo
        if abs(w - v) > 1e-9:
            notes.append(f"{p.name} = {v:.3f} {p.unit} is outside [{lo:.3f}, {hi:.3f}] {p.unit}: built with {w:.3f}")
            out[p.name] = w
        elif free and not (p.min <= v <= p.max):
            notes.append(f"{p.name} = {v:.3f} {p.unit} is outside its catalog range [{p.min:g}, {p.max:g}] {p.unit}: built as measured")
    return out, notes


def model_from_measurements(doc: dict[str, Any], solid: bool = True):
    """(catalog Model, warnings) from a measurements document (measure stage).

    A rotational product is revolved from its measured profile; where the CAD kernel cannot
    revolve that profile (a figurine's outline can cross itself), the archetype is built from
    its measured parameters instead, as a product that is not rotational would be. The
    parameters are built as measured, or brought to the nearest valid values where the builder
    cannot make them. With ``solid`` each build must also give the CAD kernel's solid (the STEP
    export needs it). Raises ModelError when none of these builds."""
    import catalog

    code = doc["archetype"]
    notes: list[str] = []
    if doc.get("rotational") and doc.get("profile"):
        prof = np.asarray(doc["profile"], float)
        try:
            model = catalog.revolve(prof)
            _check_model(model, solid)
            return model, []
        except (catalog.CatalogError, ModelError) as exc:
            notes.append(f"the measured profile cannot be revolved ({exc}): built from archetype {code}'s parameters")
    arch = catalog.get(code)
    measured = {k: float(v) for k, v in doc["parameters"].items()}
    bad = sorted(k for k, v in measured.items() if not np.isfinite(v))
    if bad:
        raise ModelError(f"archetype {code} cannot be built: the measurement gave no value for {', '.join(bad)}")
    rotational = bool(doc.get("rotational"))
    params, size_notes = _nearest_valid(arch, measured, free_sizes=True)
    try:
        model = arch.build(params, rotational=rotational, free_sizes=True)
        _check_model(model, solid)
        failure = None
    except (catalog.CatalogError, ModelError) as exc:  # at the measured sizes: fall back to the ranges
        model, failure = None, str(exc)
    clamped, clamp_notes = _nearest_valid(arch, measured)
    if model is not None:
        return model, notes + size_notes
    notes += clamp_notes + [f"built within the catalog's ranges: at the measured sizes {failure}"]
    try:
        model = arch.build(clamped, rotational=rotational)
        _check_model(model, solid)
    except (catalog.CatalogError, ModelError) as exc:
        raise ModelError(f"archetype {code} cannot be built from the measured parameters, nor from the nearest "
                         f"valid ones: {exc}") from exc
    return model, notes


def _check_model(model, solid: bool = True) -> None:
    """Raise ModelError unless the model's mesh is a closed solid (and, with ``solid``, the CAD
    kernel makes its solid: the STEP export needs it)."""
    import catalog

    mesh = model.mesh
    if not (mesh.is_watertight and mesh.volume > 0):
        raise ModelError("the model's mesh is not a closed solid")
    if solid:
        try:
            model.solid
        except catalog.CatalogError as exc:
            raise ModelError(f"the CAD kernel cannot make the solid: {exc}") from exc
        except Exception as exc:  # noqa: BLE001 - OCC's own failures (StdFail_NotDone, ...) carry no common base
            raise ModelError(f"the CAD kernel cannot make the solid: {type(exc).__name__}: {exc}") from exc


def model_with_fallbacks(doc: dict[str, Any], others: list[dict[str, Any]] = (), solid: bool = True) -> tuple[Any, list[str], dict[str, Any]]:
    """(model, warnings, the measurements document it was built from): the measured archetype
    (`model_from_measurements`: its profile, its parameters, the nearest valid ones), else each
    of the other measured candidates ``others`` in turn (the measure stage's order). Raises
    ModelError naming every failure when nothing builds."""
    failures = []
    for i, d in enumerate([doc, *others]):
        try:
            model, notes = model_from_measurements(d, solid)
        except (ModelError, KeyError, ValueError) as exc:
            failures.append(f"{d.get('archetype')}: {exc}")
            continue
        if i:
            notes = [f"archetype {doc.get('archetype')} could not be built ({'; '.join(failures)}): built as the "
                     f"next candidate, {d['archetype']}"] + notes
        return model, notes, d
    raise ModelError("no model could be built: " + "; ".join(failures))


def _other_candidates(job_dir: Path, chosen: str | None) -> list[dict[str, Any]]:
    """The measure stage's other measured candidates (``measure/candidates.json``), best first."""
    try:
        docs = json.loads((job_dir / "measure" / "candidates.json").read_text())
    except (OSError, ValueError):
        return []
    return [d for d in docs if isinstance(d, dict) and d.get("archetype") not in (None, chosen) and "parameters" in d]


def lod_meshes(mesh: trimesh.Trimesh, budgets) -> dict[int, trimesh.Trimesh]:
    """Decimated copies of ``mesh`` with at most each budget of triangles (libigl)."""
    import igl

    out = {}
    V = np.asarray(mesh.vertices, float)
    Fc = np.asarray(mesh.faces, np.int64)
    for n in sorted(budgets, reverse=True):
        if len(Fc) <= n:
            out[n] = mesh.copy()
            continue
        r = igl.decimate(V, Fc, int(n))
        U, G = (r[1], r[2]) if isinstance(r[0], (bool, np.bool_)) else (r[0], r[1])
        out[n] = trimesh.Trimesh(np.asarray(U), np.asarray(G), process=True)
    return out


def write_glb(mesh: trimesh.Trimesh, path: Path, metadata: dict | None = None) -> int:
    g = mesh.copy()
    g.apply_transform(GLTF_FROM_PRODUCT)
    if metadata:
        g.metadata = dict(metadata)
    data = g.export(file_type="glb")
    Path(path).write_bytes(data)
    return len(data)


def build_model(job_dir: Path, config: ModelConfig | None = None,
                parameters: dict[str, float] | None = None) -> dict[str, Any]:
    """Run the modeling stage on ``job_dir/measure`` (and the pose from ``job_dir/views``);
    writes ``job_dir/model``. Returns the model.json document.

    ``parameters`` (name -> value; an operator's, checked by the caller against the measured
    archetype's parameters) replace the measured values of those names: the model is then built
    from the parameters, never from the revolved profile (which would ignore them), and the
    measure stage's other candidates are not tried (the values are the measured archetype's).
    They are recorded in the stage's ``inputs``, as ``results.operator_parameters`` and, their
    names, as model.json's ``overridden``."""
    cfg = config or ModelConfig()
    job_dir = Path(job_dir)
    read_stage(job_dir, "measure")
    mpath = job_dir / "measure" / "measurements.json"
    if not mpath.is_file():
        raise StageInputError(f"{mpath} is missing: the measure stage did not write it")
    doc = json.loads(mpath.read_text())
    given = {k: float(v) for k, v in (parameters or {}).items()}
    if given:
        doc["parameters"] = {**doc.get("parameters", {}), **given}
        doc.pop("profile", None)          # a revolved profile would ignore the parameters
    pose = np.eye(4)
    vj = job_dir / "views" / "views.json"
    if vj.is_file():
        pose = np.asarray(json.loads(vj.read_text()).get("pose_in_rig", np.eye(4).tolist()), float)
    # the model stands on the silhouettes' axis: the views' product frame moved by the measured
    # offset of the silhouettes' centre lines
    off = doc.get("silhouette", {}).get("centre_offset_mm", [0.0, 0.0])
    shift = np.eye(4)
    shift[:2, 3] = off
    pose = pose @ shift
    inputs: dict[str, Any] = {"measurements": str(mpath), "views": str(vj)}
    if given:
        inputs["parameters"] = given
    with open_stage(job_dir, STAGE, inputs=inputs, config=cfg) as st:
        with st.timed("build"):
            others = [] if given else _other_candidates(job_dir, doc.get("archetype"))
            model, notes, built = model_with_fallbacks(doc, others, cfg.step)
            mesh = model.mesh
        if built is not doc:
            st.results.update({"archetype": built["archetype"], "rotational": bool(model.rotational),
                               "parameters": built["parameters"], "needs_review": True})
            doc = built
        for n in notes:
            st.warn(n)
        formats = ("step", "glb", "obj", "stl") if cfg.step else ("glb", "obj", "stl")
        with st.timed("export"):
            paths = model.export(st.dir, formats)
        with st.timed("lod"):
            lods = {}
            meta = {"archetype": doc["archetype"], "parameters": model.params}
            for n, m in lod_meshes(mesh, cfg.lods).items():
                name = f"model_lod{n}.glb"
                size = write_glb(m, st.dir / name, meta)
                lods[str(n)] = {"path": name, "triangles": int(len(m.faces)), "bytes": size}
        qm = model.quad_mesh
        out = {
            "archetype": doc["archetype"], "rotational": bool(model.rotational), "parameters": model.params,
            "pose_in_rig": pose.tolist(), "frame": "product (mm, Z up, base on z = 0); glb: metres, Y up",
            "outputs": {k: p.name for k, p in paths.items()}, "lods": lods,
            "mesh": {"triangles": int(len(mesh.faces)), "quads": int(qm.n_quads), "vertices": int(len(mesh.vertices)),
                     "bytes": int((st.dir / "model.glb").stat().st_size), "watertight": bool(mesh.is_watertight)},
            "warnings": list(st.warnings),
        }
        if given:
            out["overridden"] = sorted(given)     # the parameters built from the given values
        write_json(st.dir / "model.json", out)
        st.outputs.update({k: p.name for k, p in paths.items()})
        st.outputs["model"] = "model.json"
        st.results.update({"pose_in_rig": pose.tolist(), "mesh": out["mesh"], "lods": lods})
        if given:
            st.results["operator_parameters"] = given
    return out
