"""Small stand-ins for the pipeline stages after the capture, for the station's tests.

They do real, quick work on the job folder (read every captured image, triangulate and
export a model, draw six orthographic views) and write their folders and stage.json with
`pipeline.stage.open_stage`, as the real stages do. The capture stage is the real one.
"""
from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import trimesh

from pipeline.stage import open_stage
from station.stages import Stage, capture_stage, stage_options

ORTHO = {"front": (0, 2), "rear": (0, 2), "left": (1, 2), "right": (1, 2), "top": (0, 1), "bottom": (0, 1)}


def check_images(job_dir: Path, settings) -> None:
    """'reconstruct': decodes every captured image; records how many and their mean level."""
    with open_stage(job_dir, "reconstruct", {"capture": str(job_dir / "capture")}, None) as st:
        imgs = sorted((job_dir / "capture" / "images").glob("*.png"))
        levels = [float(cv2.imread(str(p)).mean()) for p in imgs]
        if not imgs:
            raise RuntimeError("no images")
        st.results.update({"images": len(imgs), "mean_level": float(np.mean(levels))})
        hold = Path(settings.data_dir) / "hold-reconstruct"
        while hold.exists():          # the restart test stops the worker here
            time.sleep(0.05)


def classify(job_dir: Path, settings) -> None:
    with open_stage(job_dir, "classify", {}, None) as st:
        st.results.update({"catalogable": True, "archetype": "040101", "rotational": True,
                           "confidence": {"family": 0.93, "archetype": 0.88},
                           "candidates": [{"code": "040101", "score": 0.88}, {"code": "040103", "score": 0.07}]})


def model(job_dir: Path, settings) -> None:
    """'model': a round linear bottle (a cylinder) of the (overridden) parameters, exported as GLB, STL, OBJ."""
    ov = {}
    if (job_dir / "overrides.json").is_file():
        ov = json.loads((job_dir / "overrides.json").read_text())
    params = {"height": 120.0, "squareness": 2.0, "width_0": 80.0, "depth_0": 80.0} | ov.get("parameters", {})
    with open_stage(job_dir, "model", {"overrides": ov}, None) as st:
        mesh = trimesh.creation.cylinder(radius=params["width_0"] / 2, height=params["height"], sections=48)
        mesh.apply_translation([0, 0, params["height"] / 2])
        mesh.export(st.dir / "model.stl")
        mesh.export(st.dir / "model.obj")
        glb = mesh.copy()
        glb.apply_scale(0.001)
        glb.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
        glb.export(st.dir / "model.glb")
        st.outputs.update({"glb": "model.glb", "stl": "model.stl", "obj": "model.obj"})
        st.results.update({"parameters": params, "archetype": ov.get("archetype", "040101"),
                           "mesh": {"triangles": len(mesh.faces), "bytes": os.path.getsize(st.dir / "model.glb")}})


def views(job_dir: Path, settings) -> None:
    """'views': six orthographic silhouettes of the model, 0.5 mm per pixel."""
    mesh = trimesh.load(job_dir / "model" / "model.stl")
    with open_stage(job_dir, "views", {}, None) as st:
        for name, (a, b) in ORTHO.items():
            xy = mesh.vertices[:, [a, b]] * 2.0
            xy[:, 0] -= xy[:, 0].min() - 10
            xy[:, 1] = xy[:, 1].max() - xy[:, 1] + 10
            img = np.full((int(xy[:, 1].max()) + 20, int(xy[:, 0].max()) + 20, 3), 40, np.uint8)
            hull = cv2.convexHull(xy.astype(np.int32))
            cv2.fillPoly(img, [hull], (200, 210, 225))
            cv2.imwrite(str(st.dir / f"color_{name}.png"), img)
        (st.dir / "views.json").write_text(json.dumps({"mm_per_px": 0.5}))


STAGES = [
    Stage("capture", "capturing", capture_stage),
    Stage("reconstruct", "reconstructing", check_images),
    Stage("classify", "classifying", classify),
    Stage("model", "modeling", model, remodel=True),
    Stage("views", "modeling", views),
]



def broken_model(job_dir: Path, settings) -> None:
    """'model' that fails as a library fault would (not one of the pipeline's own errors)."""
    raise ZeroDivisionError("float division by zero")


#: The same stages with a model stage that fails.
FAILING_MODEL = [s if s.name != "model" else Stage("model", "modeling", broken_model, remodel=True) for s in STAGES]


def slow_measure(job_dir: Path, settings) -> None:
    """'measure' that takes its time: ``[pipeline.measure] sleep_s``, and as long as the file
    ``<data_dir>/hold-measure-<thread name>`` exists. Each run appends ``start <who>`` and
    ``end <who>`` (``<pid>:<thread name>``) to ``<data_dir>/measure-runs.log`` and records
    who it was in its outputs, written before and after the wait."""
    data = Path(settings.data_dir)
    who = f"{os.getpid()}:{threading.current_thread().name}"

    def note(event: str) -> None:
        with open(data / "measure-runs.log", "a") as fh:
            fh.write(f"{event} {who}\n")

    note("start")
    with open_stage(job_dir, "measure", {"capture": str(job_dir / "capture")}, None) as st:
        (st.dir / "measurements.json").write_text(json.dumps({"by": who}))
        t_end = time.monotonic() + float(stage_options(settings, "measure").get("sleep_s", 0.0))
        hold = data / f"hold-measure-{threading.current_thread().name}"
        while time.monotonic() < t_end or hold.exists():
            time.sleep(0.02)
        (st.dir / "parameters.json").write_text(json.dumps({"height": 120.0, "by": who}))
        st.results.update({"by": who})
    note("end")


#: A captured job's slow stage between the capture and the model (the lease tests).
SLOW = [STAGES[0], Stage("measure", "measuring", slow_measure), STAGES[3]]
