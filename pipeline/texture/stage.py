"""The texture stage on a job folder: ``job/model/``, ``job/reconstruct/`` and the capture in,
``job/texture/`` out."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from pipeline.stage import StageRun, open_stage, read_stage
from pipeline.texture.bake import SEEN, UNSEEN, BakeResult, bake_texture
from pipeline.texture.config import TextureConfig
from pipeline.texture.inputs import capture_views, model_pose, model_surface, read_json, rig_lighting
from pipeline.texture.output import coverage_image, texture_image, write_png
from pipeline.texture.usd import write_exports

STAGE = "texture"
#: The textured GLB's roughness where neither the config nor the bake gives one.
DEFAULT_ROUGHNESS = 0.5


def _capture_dir(job_dir: Path, rec: dict[str, Any], capture_dir: Path | None) -> Path:
    """The capture folder: the one given, the job's ``capture/``, else the one reconstruct read."""
    if capture_dir is not None:
        return Path(capture_dir)
    if (job_dir / "capture").is_dir():
        return job_dir / "capture"
    return Path((rec.get("inputs") or {}).get("capture", job_dir / "capture"))


def material_roughness(cfg: TextureConfig, result: BakeResult) -> float:
    """The textured GLB's roughnessFactor: the configured one, else the bake's (else DEFAULT_ROUGHNESS)."""
    if cfg.roughness >= 0:
        return cfg.roughness
    return result.roughness if result.roughness is not None else DEFAULT_ROUGHNESS


def _write(st: StageRun, result: BakeResult, mesh, model, cfg: TextureConfig, doc: dict[str, Any]) -> None:
    """texture.png and coverage.png into the stage's folder, and every textured export
    (`pipeline.texture.usd.write_exports`: the textured GLB and its levels of detail, OBJ + MTL +
    PNG, USDZ, and where the layout is the catalog's, the subdivision cage)."""
    tex = texture_image(result.colour, cfg.size)
    write_png(st.dir / "texture.png", tex)
    write_png(st.dir / "coverage.png", coverage_image(result.coverage, cfg.size))
    rec = write_exports(st.dir, mesh, tex, model, {"archetype": doc.get("archetype"), "parameters": doc.get("parameters")},
                        roughness=material_roughness(cfg, result), size=cfg.size)
    st.outputs.update({"texture": "texture.png", "coverage": "coverage.png", **rec["outputs"]})
    for note in rec["notes"]:
        st.warn(note)
    st.results.update({"textured_glb_bytes": rec["bytes"]["textured_glb"], "export_bytes": rec["bytes"],
                       "textured_lods": rec["lods"]})


def texture_model(job_dir: Path, config: TextureConfig | None = None, capture_dir: Path | None = None) -> dict[str, Any]:
    """Run the texture stage on ``job_dir`` (finished ``model`` and ``reconstruct`` stages);
    writes ``job_dir/texture``; returns its results."""
    cfg = config or TextureConfig()
    job_dir = Path(job_dir)
    read_stage(job_dir, "model")
    model_json = job_dir / "model" / "model.json"
    doc = read_json(model_json, "the model stage")
    pose = model_pose(doc, model_json)
    rec = read_stage(job_dir, "reconstruct")
    cap_dir = _capture_dir(job_dir, rec, capture_dir)
    inputs = {"model": str(model_json), "masks": str(job_dir / "reconstruct" / "masks"), "capture": str(cap_dir)}
    with open_stage(job_dir, STAGE, inputs=inputs, config=cfg) as st:
        with st.timed("load"):
            mesh, layout, notes, model = model_surface(job_dir, doc, cfg.bake_size)
            cap, views = capture_views(job_dir, cap_dir, rec)
            if cfg.shading == "none":  # the colours as the images give them
                for v in views:
                    v.exposure = 1.0
            lighting, why = rig_lighting(cap) if cfg.shading == "lights" else (None, "")
        for n in notes + ([f"shading: only each view's exposure is divided out ({why})"] if why else []):
            st.warn(n)
        cpu = time.process_time()
        with st.timed("bake"):
            result = bake_texture(mesh, pose, views, cfg, lighting if cfg.shading == "lights" else None)
        cpu = time.process_time() - cpu
        with st.timed("write"):
            _write(st, result, mesh, model, cfg, doc)
        st.timings.update({f"bake_{k}": v for k, v in result.timings.items()})
        st.results.update({
            "coverage": round(result.seen_share, 4), "layout": layout,
            "shading": "lights" if lighting is not None and cfg.shading == "lights" else
                       ("exposure" if cfg.shading != "none" else "none"),
            "views_used": result.views_used, "views_offered": len(views), "gains": result.gains,
            "texels": int((result.coverage > 0).sum()), "coverage_values": {"seen": SEEN, "unseen": UNSEEN, "off_model": 0},
            "bake_s": st.timings["bake"], "bake_cpu_s": round(cpu, 3), "roughness": result.roughness,
            "roughness_spread": result.roughness_spread, "material_roughness": material_roughness(cfg, result),
        })
    return dict(st.results)
