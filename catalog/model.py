"""A built archetype: its CAD solid, its quad mesh and its exports."""
from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path
from typing import Mapping

import numpy as np

from catalog import uv
from catalog.errors import BuildError
from catalog.mesh import QuadMesh
from catalog.shape import Revolved, Stack

# glTF is metres, Y up; the station is millimetres, Z up.
GLTF_FROM_PRODUCT = np.array(
    [[0.001, 0, 0, 0], [0, 0, 0.001, 0], [0, -0.001, 0, 0], [0, 0, 0, 1]], dtype=float
)


def circular_profile(stack: Stack) -> Revolved:
    """The (radius, z) profile of a stack of circular sections, for a revolve: smooth runs
    become splines, ruled runs straight lines, steps horizontal lines."""
    pts: list[tuple[float, float]] = []
    smooth: list[bool] = []
    for run in stack.runs:
        for z, sec in run.stations:
            a, _ = sec.half_extents
            if pts:
                if abs(pts[-1][0] - a) < 1e-9 and abs(pts[-1][1] - z) < 1e-9:
                    continue
                step = abs(pts[-1][1] - z) < 1e-9
                smooth.append(run.kind == "smooth" and not step and (z, sec) != run.stations[0])
            pts.append((a, z))
    return Revolved(np.array(pts), smooth)


class Model:
    """An archetype built from one parameter set.

    mesh : watertight `trimesh.Trimesh`, mm, product frame (base on z = 0, axis on Z), with
        `metadata['archetype']` and `metadata['parameters']`.
    quad_mesh : the quad-dominant mesh the OBJ is written from, with its UV layout
        (`catalog.uv`; computed on first use). `quad_mesh_at(level)`: coarser ones (LODs) in
        the same layout.
    solid : the cadquery solid (built on first use; importing cadquery takes seconds).
    """

    def __init__(self, archetype, params: Mapping[str, float], rotational: bool = False, shape=None):
        self.archetype = archetype
        self.params = dict(params)
        self.rotational = rotational
        if shape is None:
            shape = archetype.make(self.params)
            if rotational and isinstance(shape, Stack):
                shape = circular_profile(shape)
        self.shape = shape

    @property
    def code(self) -> str | None:
        return self.archetype.code if self.archetype is not None else None

    @property
    def overall(self) -> tuple[float, float, float]:
        """Declared (width, depth, height), mm."""
        if self.archetype is None:
            lo, hi = self.mesh.bounds
            return tuple(float(x) for x in hi - lo)
        return self.archetype.overall(self.params)

    @cached_property
    def quad_mesh(self) -> QuadMesh:
        return uv.textured_mesh(self, 0)

    def quad_mesh_at(self, level: int, uv_reference: uv.Reference = None) -> QuadMesh:
        """The quad mesh at a detail level (0: `quad_mesh`; 1, 2: fewer samples per ring and
        fewer sections, `catalog.shape.DETAIL_RING_SAMPLES`), with UVs in the same islands and
        rectangles as level 0, so that LODs share one texture. `uv_reference`: the parameters
        (or "defaults") the layout is made from, so that a re-modelled product keeps its UVs
        (`catalog.uv.model_layout`); None: this model's own."""
        if level == 0 and uv_reference is None:
            return self.quad_mesh
        return uv.textured_mesh(self, level, uv_reference)

    @cached_property
    def mesh(self):
        tm = self.quad_mesh.to_trimesh({"archetype": self.code, "parameters": dict(self.params), "rotational": self.rotational})
        if tm.volume < 0:
            raise BuildError(f"mesh of {self.code} is inside out")
        return tm

    @cached_property
    def solid(self):
        s = self.shape.solid()
        if not s.isValid():
            raise BuildError(f"the CAD solid of {self.code} with {self.params} is not valid")
        return s

    def params_record(self) -> dict:
        return {
            "archetype": self.code,
            "name": self.archetype.name if self.archetype is not None else "revolved profile",
            "rotational": self.rotational,
            "units": "mm",
            "parameters": self.params,
            "overall_mm": [round(float(x), 4) for x in self.overall],
        }

    def export(self, out_dir: Path, formats: tuple[str, ...] = ("step", "glb", "obj", "stl")) -> dict[str, Path]:
        """Write model.step (mm), model.glb (m, Y up), model.obj (quads, mm), model.stl (mm)
        and params.json into `out_dir`; return the paths by format."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        paths: dict[str, Path] = {}
        if "step" in formats:
            import cadquery as cq

            p = out_dir / "model.step"
            cq.exporters.export(cq.Workplane("XY").add(self.solid), str(p), exportType="STEP")
            paths["step"] = p
        if "stl" in formats:
            p = out_dir / "model.stl"
            self.mesh.export(p, file_type="stl")
            paths["stl"] = p
        if "glb" in formats:
            p = out_dir / "model.glb"
            g = self.mesh.copy()
            g.apply_transform(GLTF_FROM_PRODUCT)
            g.metadata = {"archetype": self.code, "parameters": self.params}
            p.write_bytes(g.export(file_type="glb"))
            paths["glb"] = p
        if "obj" in formats:
            p = out_dir / "model.obj"
            self.quad_mesh.untextured().write_obj(p, header=f"capture-station archetype {self.code}\nunits: mm, Z up, product frame")
            paths["obj"] = p
        p = out_dir / "params.json"
        p.write_text(json.dumps(self.params_record(), indent=2) + "\n")
        paths["params"] = p
        return paths
