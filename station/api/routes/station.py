"""/api/v1/devices, /rig/estop, /skus, /catalog, /events: the station as a whole."""
from __future__ import annotations

import asyncio
import csv
import io
import json
import time

from fastapi import APIRouter, File, HTTPException, Query, Request, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse

from station.api.deps import OperatorDep, SettingsDep, StoreDep
from station.api.schemas import Estop
from station.jobs import check_sku

router = APIRouter(tags=["station"])


@router.get("/health")
def health(store: StoreDep, settings: SettingsDep) -> dict:
    return {"ok": True, "simulated": settings.simulated, "estop": store.flag("estop"), "counts": store.counts()}


@router.get("/devices")
def devices(store: StoreDep, settings: SettingsDep) -> dict:
    """The last health report of every rig device (the capture worker refreshes it)."""
    devs = [d.public() for d in store.devices()]
    return {"simulated": settings.simulated, "estop": store.flag("estop"), "devices": devs,
            "ok": bool(devs) and all(d["ok"] for d in devs)}


@router.post("/rig/estop", openapi_extra={"requestBody": {"required": False, "content": {
    "application/json": {"schema": Estop.model_json_schema()}}}})
async def engage_estop(request: Request, store: StoreDep) -> dict:
    """Engage the e-stop: the capture worker aborts a capture in progress (the trigger box and
    the turntable get their ABORT commands; the capture is kept as aborted), the lights go off,
    and captures are refused until it is cleared.

    Never refused (fail-safe): no login, no token, from any page, with any body or none; the
    ``reason`` of a JSON body ``{"reason": ...}`` is recorded when there is one. Clearing it
    (DELETE) is an operator action."""
    value = {"reason": await _estop_reason(request), "at": time.time()}
    await run_in_threadpool(store.set_flag, "estop", value)
    return {"estop": value}


async def _estop_reason(request: Request) -> str:
    raw = b""
    try:
        async for chunk in request.stream():
            raw += chunk
            if len(raw) > 4096:
                break
        reason = json.loads(raw)["reason"]
    except Exception:  # noqa: BLE001 - whatever the body, the e-stop is engaged
        return "operator"
    return reason[:500] if isinstance(reason, str) and reason.strip() else "operator"


@router.delete("/rig/estop", dependencies=[OperatorDep])
def clear_estop(store: StoreDep) -> dict:
    store.set_flag("estop", None)
    return {"estop": None}


@router.post("/skus/import", dependencies=[OperatorDep])
async def import_skus(store: StoreDep, settings: SettingsDep, file: UploadFile = File(...)) -> dict:
    """A work list of SKUs from CSV: a column ``sku`` (and optionally ``name``), or SKU[,name] rows."""
    raw = await file.read(int(min(settings.max_upload_mb, 16) * 2**20) + 1)
    if len(raw) > min(settings.max_upload_mb, 16) * 2**20:
        raise HTTPException(413, "the CSV file is larger than 16 MiB")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise HTTPException(422, "the CSV file is not UTF-8 text") from None
    rows = [r for r in csv.reader(io.StringIO(text)) if any(c.strip() for c in r)]
    if not rows:
        raise HTTPException(422, "the CSV file has no rows")
    head = [c.strip().lower() for c in rows[0]]
    si, ni, start = 0, 1, 0
    if "sku" in head:
        si, ni, start = head.index("sku"), head.index("name") if "name" in head else -1, 1
    out = []
    for n, r in enumerate(rows[start:], start + 1):
        sku = r[si].strip() if si < len(r) else ""
        try:
            sku = check_sku(sku)
        except Exception as exc:  # noqa: BLE001
            raise HTTPException(422, f"CSV line {n}: {exc}") from None
        out.append((sku, r[ni].strip()[:256] if 0 <= ni < len(r) else ""))
    await run_in_threadpool(store.import_skus, out)
    return {"imported": len(out), "worklist": store.worklist()}


@router.get("/skus/worklist")
def worklist(store: StoreDep) -> dict:
    return {"worklist": store.worklist()}


_CATALOG: list | None = None


@router.get("/catalog")
def catalog_list() -> dict:
    """The archetypes (code, name, parameters) for the dashboard's override form."""
    global _CATALOG
    if _CATALOG is None:
        try:
            import catalog
            _CATALOG = [{"code": a.code, "family": a.family, "name": a.name,
                         "params": [{"name": p.name, "unit": p.unit, "min": p.min, "max": p.max,
                                     "default": p.default} for p in a.params]} for a in catalog.archetypes()]
        except ImportError:
            _CATALOG = []
    return {"archetypes": _CATALOG}


@router.get("/events")
async def events(request: Request, store: StoreDep, settings: SettingsDep,
                 since: float | None = Query(None, description="Only changes after this time (updated_ts)."),
                 max_s: float = Query(0, ge=0, le=3600, description="End the stream after this long (0: never).")):
    """Live progress as server-sent events: ``job`` (a job changed), ``station`` (e-stop, counts)."""
    start = time.time() if since is None else since

    async def stream():
        last = start
        seen: dict[int, float] = {}
        t_end = time.monotonic() + max_s if max_s else None
        last_station = None
        yield "retry: 2000\n\n"
        while True:
            rows, _ = await run_in_threadpool(store.list_jobs, None, None, 500, 0, last - 1e-3, False)
            for j in rows:
                if seen.get(j.id) == j.updated_at:
                    continue
                seen[j.id] = j.updated_at
                last = max(last, j.updated_at)
                yield f"event: job\nid: {j.updated_at:.6f}\ndata: {json.dumps(j.public())}\n\n"
            st = {"estop": await run_in_threadpool(store.flag, "estop"), "counts": await run_in_threadpool(store.counts)}
            if st != last_station:
                last_station = st
                yield f"event: station\ndata: {json.dumps(st)}\n\n"
            else:
                yield ": ping\n\n"
            if t_end is not None and time.monotonic() >= t_end:
                return
            if await request.is_disconnected():
                return
            await asyncio.sleep(settings.poll_s)

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
