"""The FastAPI application: REST API under /api/v1 (OpenAPI at /api/v1/openapi.json), the
dashboard pages and their static files.

    app = create_app(load_settings())
"""
from __future__ import annotations

import logging
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from station.config import Settings
from station.db import Store
from station.errors import EstopEngaged, JobError, SettingsError, StationError, UploadError
from station.stages import Stage, load_stages

log = logging.getLogger("station.app")
WEB = Path(__file__).parent / "web"
UPLOAD_PATHS = ("/api/v1/uploads", "/api/v1/skus/import")


class BodyLimit:
    """Refuses request bodies over the upload limit (413) before reading them, and stops
    reading one that grows past it (a missing or lying Content-Length)."""

    def __init__(self, app, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["path"] not in UPLOAD_PATHS:
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        try:
            declared = int(headers.get(b"content-length", b"0"))
        except ValueError:
            declared = 0
        if declared > self.limit:
            return await _too_large(send, self.limit)
        seen = 0

        async def limited():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.limit:
                    raise UploadError(f"the upload is larger than {self.limit / 2**20:g} MiB", 413)
            return msg

        return await self.app(scope, limited, send)


async def _too_large(send, limit: int) -> None:
    body = JSONResponse({"detail": f"the upload is larger than {limit / 2**20:g} MiB"}, 413).body
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


def create_app(settings: Settings, stages: list[Stage] | None = None, store: Store | None = None) -> FastAPI:
    settings.check()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    settings.jobs_dir.mkdir(parents=True, exist_ok=True)
    app = FastAPI(title="capture-station", version="1", openapi_url="/api/v1/openapi.json",
                  docs_url="/api/v1/docs", redoc_url=None,
                  description="Capture queue, live progress, review and downloads of the capture station.")
    app.state.settings = settings
    app.state.store = store or Store(settings.db_url)
    app.state.stages = stages if stages is not None else load_stages(settings.stages)

    from station.api.routes import jobs as jobs_routes
    from station.api.routes import station as station_routes
    from station.web import pages

    app.include_router(jobs_routes.router, prefix="/api/v1")
    app.include_router(station_routes.router, prefix="/api/v1")
    app.include_router(pages.router)
    app.mount("/static", StaticFiles(directory=WEB / "static"), name="static")
    app.add_middleware(BodyLimit, limit=int(settings.max_upload_mb * 2**20))

    def err(status: int, msg: str, **extra) -> JSONResponse:
        return JSONResponse({"detail": msg, **extra}, status_code=status)

    @app.exception_handler(JobError)
    async def _job_error(request: Request, exc: JobError):
        return err(exc.status, str(exc))

    @app.exception_handler(UploadError)
    async def _upload_error(request: Request, exc: UploadError):
        return err(exc.status, str(exc))

    @app.exception_handler(EstopEngaged)
    async def _estop(request: Request, exc: EstopEngaged):
        return err(409, str(exc))

    @app.exception_handler(SettingsError)
    async def _settings(request: Request, exc: SettingsError):
        return err(500, str(exc))

    @app.exception_handler(StationError)
    async def _station(request: Request, exc: StationError):
        return err(400, str(exc))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errors = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", "")} for e in exc.errors()]
        first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
        return err(422, f"{'.'.join(map(str, first['loc']))}: {first['msg']}", errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _any(request: Request, exc: Exception):
        log.exception("unhandled error on %s", request.url.path)
        return err(500, f"internal error ({type(exc).__name__}); see the station log")

    return app
