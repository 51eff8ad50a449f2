"""The job report composed from the stages' stage.json, and the measured dimensions drawn on the views."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.stage import open_stage
from station.stages import Stage, compose_report, measured_overlays


def _noop(job_dir, settings):  # the report only reads the folders
    pass


def test_measured_overlays_in_view_pixels(tmp_path):
    views = tmp_path / "views"
    views.mkdir()
    sil = np.zeros((200, 200), np.uint8)
    sil[20:180, 40:160] = 255                                   # base on row 179
    cv2.imwrite(str(views / "silhouette_front.png"), sil)
    (views / "views.json").write_text(json.dumps({"views": {"front": {
        "origin_mm": [-50.0, 0.0, 100.0], "right": [1, 0, 0], "down": [0, 0, -1], "mm_per_px": 0.5,
        "silhouette": "silhouette_front.png"}}}))
    (tmp_path / "measure").mkdir()
    (tmp_path / "measure" / "measurements.json").write_text(json.dumps({"measurements": [
        {"name": "height", "value": 80.0, "unit": "mm", "view": "front"},
        {"name": "width_0", "value": 60.0, "unit": "mm", "view": "front", "z_mm": 10.0},
        {"name": "squareness", "value": 3.0, "unit": "1", "view": "top"}]}))
    ov = measured_overlays(tmp_path)
    assert list(ov) == ["front"] and len(ov["front"]) == 2
    h, w = ov["front"]
    assert (h["x0"], h["y0"], h["x1"], h["y1"]) == (100.0, 179.0, 100.0, 19.0) and h["label"] == "height 80.0"
    assert (w["x0"], w["y0"], w["x1"], w["y1"]) == (40.0, 159.0, 160.0, 159.0)


def test_report_gathers_the_stages(tmp_path):
    with open_stage(tmp_path, "classify", {}, None) as st:
        st.results.update({"catalogable": True, "archetype": "040101", "confidence": {"family": 0.9},
                           "needs_review": True})
        st.warn("low contrast")
    with open_stage(tmp_path, "model", {}, None) as st:
        (st.dir / "model.glb").write_bytes(b"glTF")
        st.outputs.update({"glb": "model.glb", "params": "params.json"})
        st.results.update({"parameters": {"height": 120.0}, "pose_in_rig": np.eye(4).tolist()})
    stages = [Stage("capture", "capturing", _noop), Stage("classify", "classifying", _noop),
              Stage("model", "modeling", _noop)]
    rep = compose_report(tmp_path, stages, {"id": 7, "sku": "S", "name": "n", "source": "rig"})
    assert rep["archetype"] == "040101" and rep["catalogable"] is True and rep["confidence"] == {"family": 0.9}
    assert rep["parameters"] == {"height": 120.0} and rep["outputs"] == {"glb": "model/model.glb"}
    assert rep["needs_review"] and rep["review_reasons"] == ["classify"]
    assert rep["warnings"] == ["classify: low contrast"] and set(rep["timings_s"]) == {"classify", "model", "total"}
    assert rep["timings_s"]["total"] == pytest.approx(rep["timings_s"]["classify"] + rep["timings_s"]["model"], abs=1e-3)
    assert rep["job"]["id"] == 7 and rep["written_by"] == "station"
    # a report written by a pipeline stage itself is kept as it is
    (tmp_path / "report.json").write_text(json.dumps({"archetype": "050102"}))
    assert compose_report(tmp_path, stages) == {"archetype": "050102"}
    assert Path(tmp_path / "model" / "stage.json").is_file()
