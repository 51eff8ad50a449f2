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

The package's modules (this module re-exports their public names):

  `pipeline.model.config`  `ModelConfig`, the stage's options;
  `pipeline.model.errors`  `ModelError`;
  `pipeline.model.build`   the archetype builder: `model_from_measurements`, `model_with_fallbacks`;
  `pipeline.model.glb`     the GLB files: `write_glb`, `lod_meshes`;
  `pipeline.model.stage`   `build_model`: the stage on a job folder and its files.
"""
from __future__ import annotations

from pipeline.model.build import model_from_measurements, model_with_fallbacks
from pipeline.model.config import ModelConfig
from pipeline.model.errors import ModelError
from pipeline.model.glb import lod_meshes, write_glb
from pipeline.model.stage import STAGE, build_model

__all__ = ["ModelConfig", "ModelError", "build_model", "model_from_measurements", "model_with_fallbacks", "lod_meshes",
           "write_glb", "STAGE"]
