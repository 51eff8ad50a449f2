"""/api/v1/captures, /uploads, /jobs: start captures, upload captures, list, inspect, act on jobs."""
from __future__ import annotations

import json
import os
import tempfile
import zipfile
from pathlib import Path

from fastapi import APIRouter, File, Form, HTTPException, Query, Request, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, Response
from starlette.background import BackgroundTask

from station import jobs as ops
from station.api.deps import JobFilePath, JobId, Offset, OperatorDep, SettingsDep, StagesDep, StoreDep
from station.api.schemas import CaptureCreate, JobDetail, JobList, JobPublic, Override, Rerun, Review
from station.db import STATES
from station.errors import UploadError
from station.report import MODEL_OUTPUTS, TEXTURE_OUTPUTS

router = APIRouter(tags=["jobs"])

#: The textured model's downloads (`station.report.TEXTURE_OUTPUTS`): kind -> (media type, the
#: download's name, from the job's stem; None: the file's own name, for the OBJ, its MTL and its
#: PNG, which name one another).
TEXTURE_DOWNLOADS = {
    "texture": ("image/png", "{stem}-texture.png"),
    "textured_glb": ("model/gltf-binary", "{stem}-textured.glb"),
    "textured_obj": ("text/plain", None),
    "mtl": ("text/plain", None),
    "textured_png": ("image/png", None),
    "usdz": ("model/vnd.usdz+zip", "{stem}.usdz"),
    "cage_usd": ("text/plain", "{stem}-cage.usda"),
    "cage_obj": ("text/plain", "{stem}-cage.obj"),
}
OUTPUT_KINDS = MODEL_OUTPUTS + TEXTURE_OUTPUTS


def _job_or_404(store, job_id: int):
    job = store.get(job_id)
    if job is None:
        raise HTTPException(404, f"job {job_id} does not exist")
    return job


def job_files(folder: Path) -> dict[str, list[str]]:
    def rel(pattern: str) -> list[str]:
        return sorted(str(p.relative_to(folder)) for p in folder.glob(pattern) if p.is_file())

    return {"images": rel("capture/images/*.png") or rel("capture/images/*"),
            "views": rel("views/color_*.png"), "silhouettes": rel("views/silhouette_*.png"),
            "deviation": rel("validate/*.png")}


def detail(store, job) -> dict:
    out = job.public()
    out["report"] = ops.report(job)
    out["queue_position"] = store.position(job.id) if job.state == "queued" else None
    out["files"] = job_files(Path(job.folder))
    return out


@router.post("/captures", status_code=202, response_model=JobPublic, dependencies=[OperatorDep])
def start_capture(body: CaptureCreate, store: StoreDep, settings: SettingsDep) -> dict:
    """Queue a capture of the product on the plate; the rig fires when the capture worker takes it."""
    return ops.new_capture(store, settings, body.sku, body.name).public()


@router.post("/uploads", status_code=201, response_model=JobPublic, dependencies=[OperatorDep])
async def upload_capture(request: Request, store: StoreDep, settings: SettingsDep, stages: StagesDep,
                         file: UploadFile = File(..., description="zip or tar(.gz) of a capture folder"),
                         sku: str = Form(...), name: str = Form("")) -> dict:
    """A job from a capture folder made elsewhere (images/, rig.json, capture.json)."""
    limit = int(settings.max_upload_mb * 2**20)
    ops.check_sku(sku)
    tmp_root = settings.data_dir / "tmp"
    tmp_root.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="upload-", suffix=".bin", dir=tmp_root)
    try:
        size = 0
        with os.fdopen(fd, "wb") as out:
            while chunk := await file.read(1 << 20):
                size += len(chunk)
                if size > limit:
                    raise UploadError(f"the upload is larger than {settings.max_upload_mb:g} MiB", 413)
                out.write(chunk)
        job = await run_in_threadpool(ops.new_upload, store, settings, stages, Path(tmp),
                                      file.filename or "upload", sku, name)
        return job.public()
    finally:
        Path(tmp).unlink(missing_ok=True)


@router.get("/jobs", response_model=None, responses={200: {"model": JobList}})
def list_jobs(store: StoreDep, state: str | None = Query(None, description="State(s), comma separated."),
              sku: str | None = Query(None, max_length=128, description="SKU contains."),
              limit: int = Query(100, ge=1, le=5000), offset: Offset = 0,
              order: str = Query("newest", pattern="^(newest|oldest)$")) -> Response:
    if state:
        bad = [s for s in state.split(",") if s not in STATES]
        if bad:
            raise HTTPException(422, f"state {bad[0]!r} is not a job state; expected one of {', '.join(STATES)}")
    rows, total = store.list_json(state, sku, limit, offset, newest_first=order == "newest")
    # a long list is the dashboard's hot path: JSON assembled from the rows, no per-item validation
    body = f'{{"total":{total},"jobs":[{",".join(rows)}],"counts":{json.dumps(store.counts())}}}'
    return Response(body, media_type="application/json")


@router.get("/jobs/{job_id}", response_model=JobDetail)
def get_job(job_id: JobId, store: StoreDep) -> dict:
    return detail(store, _job_or_404(store, job_id))


@router.post("/jobs/{job_id}/retry", response_model=JobPublic, dependencies=[OperatorDep])
def retry_job(job_id: JobId, store: StoreDep, stages: StagesDep) -> dict:
    return ops.retry(store, stages, job_id).public()


@router.post("/jobs/{job_id}/rerun", response_model=JobPublic, dependencies=[OperatorDep])
def rerun_job(job_id: JobId, body: Rerun, store: StoreDep, stages: StagesDep) -> dict:
    return ops.rerun(store, stages, job_id, body.stage).public()


@router.post("/jobs/{job_id}/override", response_model=JobPublic, dependencies=[OperatorDep])
def override_job(job_id: JobId, body: Override, store: StoreDep, stages: StagesDep) -> dict:
    """Set the archetype and/or parameters by hand; the job is re-modelled (earlier stages kept).
    Each parameter is checked against the archetype's schema (the one given, else the job's):
    422 names the field."""
    return ops.override(store, stages, job_id, body.archetype, body.parameters).public()


@router.delete("/jobs/{job_id}/override", response_model=JobPublic, dependencies=[OperatorDep])
def clear_override_job(job_id: JobId, store: StoreDep, stages: StagesDep) -> dict:
    """Clear the operator's archetype and parameters; the job is re-modelled from the measured values."""
    return ops.clear_override(store, stages, job_id).public()


@router.post("/jobs/{job_id}/review", response_model=JobPublic, dependencies=[OperatorDep])
def review_job(job_id: JobId, body: Review, store: StoreDep) -> dict:
    return ops.review(store, job_id, body.decision, body.note).public()


def _inside(folder: Path, rel: str) -> Path:
    root = folder.resolve()
    p = (root / rel).resolve()
    if root not in p.parents or not p.is_file():
        raise HTTPException(404, f"{rel} is not a file of this job")
    return p


@router.get("/jobs/{job_id}/files/{path:path}")
def job_file(job_id: JobId, path: JobFilePath, store: StoreDep) -> FileResponse:
    """One file of the job folder (images, views, stage.json, ...)."""
    job = _job_or_404(store, job_id)
    return FileResponse(_inside(Path(job.folder), path))


@router.get("/jobs/{job_id}/outputs/{kind}")
def job_output(job_id: JobId, kind: str, store: StoreDep, settings: SettingsDep):
    """Download an output: step, glb, obj, stl; the textured model's texture, textured_glb,
    textured_obj, mtl, textured_png, usdz, cage_usd, cage_obj; report, or zip (the
    whole job folder)."""
    job = _job_or_404(store, job_id)
    folder = Path(job.folder)
    stem = f"{job.sku.replace('/', '_')}-{job.id:06d}"
    if kind == "zip":
        return _zip_job(folder, stem, settings)
    if kind == "report":
        return FileResponse(_inside(folder, "report.json"), filename=f"{stem}-report.json")
    if kind not in OUTPUT_KINDS:
        raise HTTPException(422, f"output {kind!r}: expected one of {', '.join(OUTPUT_KINDS + ('report', 'zip'))}")
    rep = ops.report(job) or {}
    rel = (rep.get("outputs") or {}).get(kind)
    if not rel:
        raise HTTPException(404, f"job {job_id} has no {kind.upper()} output (state {job.state})")
    path = _inside(folder, rel)
    if kind in TEXTURE_DOWNLOADS:
        media, name = TEXTURE_DOWNLOADS[kind]
        return FileResponse(path, filename=name.format(stem=stem) if name else path.name, media_type=media)
    return FileResponse(path, filename=f"{stem}.{kind}")


def _zip_job(folder: Path, stem: str, settings) -> FileResponse:
    if not folder.is_dir():
        raise HTTPException(404, "the job folder does not exist yet")
    tmp_root = settings.data_dir / "tmp"
    tmp_root.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="job-", suffix=".zip", dir=tmp_root)
    os.close(fd)
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for p in sorted(folder.rglob("*")):
            rel = p.relative_to(folder)
            if p.is_file() and not any(part.startswith(".") for part in rel.parts):
                zf.write(p, f"{stem}/{rel}")
    return FileResponse(tmp, filename=f"{stem}.zip", media_type="application/zip",
                        background=BackgroundTask(os.unlink, tmp))

