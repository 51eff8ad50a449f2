"""The textured model's files in the job's report and downloads: a finished job whose model stage
wrote the grey GLB and whose texture stage wrote the textured exports (pipeline.texture.usd
.write_exports on a catalog bottle); each download served with its media type and name, and
the grey model where the texture is missing."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import catalog
from pipeline.model.glb import write_glb
from pipeline.stage import open_stage
from pipeline.texture.usd import write_exports
from station.api.routes.jobs import TEXTURE_DOWNLOADS
from station.report import TEXTURE_OUTPUTS
from station.stages import Stage, compose_report

#: kind -> (media type, download name) with the job's stem "SKU_1-000001" (SKU "SKU/1", job 1)
EXPECTED = {
    "glb": ("model/gltf-binary", "SKU_1-000001.glb"),
    "texture": ("image/png", "SKU_1-000001-texture.png"),
    "textured_glb": ("model/gltf-binary", "SKU_1-000001-textured.glb"),
    "textured_obj": ("text/plain", "model.obj"),
    "mtl": ("text/plain", "model.mtl"),
    "textured_png": ("image/png", "model.png"),
    "usdz": ("model/vnd.usdz+zip", "SKU_1-000001.usdz"),
    "cage_usd": ("text/plain", "SKU_1-000001-cage.usda"),
    "cage_obj": ("text/plain", "SKU_1-000001-cage.obj"),
}


def _noop(job_dir, settings):  # the report only reads the folders
    pass


STAGES = [Stage("model", "modeling", _noop), Stage("texture", "texturing", _noop)]


def _textured_job(folder: Path) -> None:
    """The model stage's grey GLB and the texture stage's files for a catalog bottle."""
    model = catalog.build("040102", catalog.get("040102").defaults())
    with open_stage(folder, "model", {}, None) as st:
        write_glb(model.mesh, st.dir / "model.glb")
        st.outputs["glb"] = "model.glb"
    tex = np.zeros((64, 64, 3), np.uint8)
    tex[:, :, 0] = 220                                  # a red label
    with open_stage(folder, "texture", {}, None) as st:
        cv2.imwrite(str(st.dir / "texture.png"), tex[..., ::-1])
        st.outputs["texture"] = "texture.png"
        rec = write_exports(st.dir, model.quad_mesh.to_trimesh_uv(), tex, model, {"archetype": model.code}, size=64)
        st.outputs.update(rec["outputs"])


def _compose(folder: Path) -> dict:
    rep = compose_report(folder, STAGES)
    (folder / "report.json").write_text(json.dumps(rep))
    return rep


@pytest.fixture
def textured(station):
    job = station.store.create_job("SKU/1", "bottle", "upload", "", str(station.settings.jobs_dir.resolve()))
    folder = Path(job.folder)
    folder.mkdir(parents=True)
    _textured_job(folder)
    _compose(folder)
    station.store.update(job.id, state="done", next_stage=None)
    return job.id, folder


def test_the_report_lists_the_textured_outputs(textured):
    _, folder = textured
    rep = json.loads((folder / "report.json").read_text())
    assert set(TEXTURE_OUTPUTS) <= set(rep["outputs"]) and set(TEXTURE_OUTPUTS) == set(TEXTURE_DOWNLOADS)
    assert rep["outputs"]["glb"] == "model/model.glb" and rep["outputs"]["textured_glb"] == "texture/model_textured.glb"
    assert rep["outputs"]["usdz"] == "texture/model.usdz" and rep["outputs"]["cage_usd"] == "texture/model_cage.usda"
    assert rep["stages"]["texture"]["outputs"]["textured_obj"] == "model.obj"


def test_downloads_return_the_files_with_their_media_types(station, textured):
    jid, folder = textured
    rep = json.loads((folder / "report.json").read_text())
    for kind, (media, name) in EXPECTED.items():
        r = station.client.get(f"/api/v1/jobs/{jid}/outputs/{kind}")
        assert r.status_code == 200, (kind, r.text)
        assert r.headers["content-type"].split(";")[0] == media, kind
        assert f'filename="{name}"' in r.headers["content-disposition"], kind
        assert r.content == (folder / rep["outputs"][kind]).read_bytes(), kind
    obj = station.client.get(f"/api/v1/jobs/{jid}/outputs/textured_obj").text
    assert "mtllib model.mtl" in obj                       # the downloads keep the names the files use
    assert "map_Kd model.png" in station.client.get(f"/api/v1/jobs/{jid}/outputs/mtl").text
    assert station.client.get(f"/api/v1/jobs/{jid}/outputs/usdz").content[:2] == b"PK"


def test_a_missing_texture_falls_back_to_the_grey_model(station, textured):
    jid, folder = textured
    (folder / "texture" / "model_textured.glb").unlink()
    rep = _compose(folder)
    assert "textured_glb" not in rep["outputs"] and rep["outputs"]["glb"] == "model/model.glb"
    missing = station.client.get(f"/api/v1/jobs/{jid}/outputs/textured_glb")
    assert missing.status_code == 404 and "no TEXTURED_GLB output" in missing.json()["detail"]
    grey = station.client.get(f"/api/v1/jobs/{jid}/outputs/glb")
    assert grey.status_code == 200 and grey.content[:4] == b"glTF"
    bad = station.client.get(f"/api/v1/jobs/{jid}/outputs/gltf")
    assert bad.status_code == 422 and "textured_glb" in bad.json()["detail"] and "usdz" in bad.json()["detail"]
