"""The FastAPI application: REST API under /api/v1 (OpenAPI at /api/v1/openapi.json), the
dashboard pages and their static files, behind `RequestGuard` (Host names, cross-site
requests, security headers) and `BodyLimit` (upload sizes).

    app = create_app(load_settings())
"""
from __future__ import annotations

import base64
import hashlib
import ipaddress
import json
import logging
import re
from pathlib import Path
from urllib.parse import urlsplit

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException as StarletteHTTPException

from station.api.deps import LoginGuard, Sessions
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


SAFE_METHODS = ("GET", "HEAD", "OPTIONS", "TRACE")
#: Accepted from anywhere, without a login, a token or a matching Host/Origin (fail-safe).
ESTOP_PATH = "/api/v1/rig/estop"
DEFAULT_PORTS = {"http": 80, "https": 443}
HOST_RE = re.compile(r"^(?:[A-Za-z0-9_.-]+|\[[0-9A-Fa-f:.]+(?:%[A-Za-z0-9_.-]+)?\])(?::\d{1,5})?$")


def _script_hashes() -> str:
    """CSP hashes of the inline scripts of the page template (the import map of three.js)."""
    html = (WEB / "templates" / "base.html").read_text()
    out = []
    for body in re.findall(r"<script\b[^>]*>(.*?)</script>", html, re.S):
        if body.strip() and "{%" not in body and "{{" not in body:
            out.append("'sha256-" + base64.b64encode(hashlib.sha256(body.encode()).digest()).decode() + "'")
    return " ".join(out)


def content_security_policy() -> str:
    return ("default-src 'self'; script-src 'self' " + _script_hashes() + "; style-src 'self'; "
            "img-src 'self' data: blob:; connect-src 'self' data: blob:; font-src 'self'; object-src 'none'; "
            "base-uri 'none'; form-action 'self'; frame-ancestors 'none'")


def _norm_host(host: str) -> str:
    host = host.strip().lower().rstrip(".")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        ip = ipaddress.ip_address(host.split("%")[0])
    except ValueError:
        return host
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return ip.compressed


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def _origin(url: str) -> tuple[str, str, int] | None:
    """(scheme, host, port) of a URL or ``host[:port]`` (``//host``), None when it has none."""
    try:
        u = urlsplit(url)
        scheme = (u.scheme or "").lower()
        port = u.port or DEFAULT_PORTS.get(scheme, 0)
        host = u.hostname
    except ValueError:
        return None
    if not host:
        return None
    return scheme, _norm_host(host), port


class RequestGuard:
    """The station's checks of every request, before any route runs (pure ASGI):

    - behind a proxy of ``trusted_proxies``: the client's address and scheme from
      X-Forwarded-For / X-Forwarded-Proto;
    - the Host header must be one of the station's names (``allowed_hosts``, the bind
      ``host``, the name the request arrived at) or an IP address: other names are refused
      with 400, so a web page whose name an attacker points at this machine (DNS rebinding)
      reaches nothing;
    - a state-changing request (POST, PUT, PATCH, DELETE) from a browser must come from the
      station's own pages: an Origin (or, without one, a Referer) of another origin, or a
      Sec-Fetch-Site of another site, is refused with 403. Clients that send none of these
      (curl, scripts with the token) are not browsers and pass;
    - every response gets X-Frame-Options: DENY, nosniff, Referrer-Policy and (but for the
      API docs page) the Content-Security-Policy of the dashboard.

    ``POST /api/v1/rig/estop`` is exempt from the Host and Origin checks: the e-stop is never refused.
    """

    def __init__(self, app, settings: Settings):
        self.app = app
        self.any_host = "*" in settings.allowed_hosts
        self.names = {_norm_host(h) for h in [*settings.allowed_hosts, settings.host] if h != "*"}
        self.proxies = {_norm_host(p) for p in settings.trusted_proxies}
        csp = content_security_policy()
        base = [(b"x-frame-options", b"DENY"), (b"x-content-type-options", b"nosniff"),
                (b"referrer-policy", b"same-origin")]
        self.headers = base + [(b"content-security-policy", csp.encode())]
        self.docs_headers = base + [(b"content-security-policy", b"frame-ancestors 'none'")]

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        if self.proxies and scope.get("client") and _norm_host(scope["client"][0]) in self.proxies:
            scope = self._forwarded(scope)
        method = scope.get("method", "GET").upper()
        path = scope.get("path", "")
        if not (method == "POST" and path.rstrip("/") == ESTOP_PATH):
            headers = Headers(scope=scope)
            why = self._bad_host(headers.get("host"), scope)
            if why:
                return await _refuse(send, 400, why)
            if method not in SAFE_METHODS:
                why = self._cross_site(headers, scope)
                if why:
                    return await _refuse(send, 403, why)
        extra = self.docs_headers if path.startswith("/api/v1/docs") else self.headers

        async def send_with_headers(msg):
            if msg["type"] == "http.response.start":
                have = {k.lower() for k, _ in msg.get("headers", [])}
                msg["headers"] = list(msg.get("headers", [])) + [(k, v) for k, v in extra if k not in have]
            await send(msg)

        return await self.app(scope, receive, send_with_headers)

    def _forwarded(self, scope):
        scope = dict(scope)
        headers = Headers(scope=scope)
        chain = [a.strip() for a in headers.get("x-forwarded-for", "").split(",") if a.strip()]
        while chain and _norm_host(chain[-1]) in self.proxies:
            chain.pop()
        if chain:
            scope["client"] = (chain[-1], 0)
        proto = headers.get("x-forwarded-proto", "").split(",")[0].strip().lower()
        if proto in ("http", "https"):
            scope["scheme"] = proto
        return scope

    def _bad_host(self, host: str | None, scope) -> str | None:
        if self.any_host:
            return None
        if not host:
            return "the request has no Host header"
        if not HOST_RE.match(host):
            return f"the Host header {host[:100]!r} is not a host name or address"
        o = _origin("//" + host)
        name = o[1] if o else ""
        if name and name in self.names:
            return None
        if name and _is_ip(name):          # an address cannot be rebound to another machine
            return None
        server = scope.get("server")
        if name and server and server[0] and _norm_host(str(server[0])) == name:
            return None
        return (f"host {host[:100]!r} is not a name of this station; if clients reach it by that name, "
                "add it to allowed_hosts (STATION_ALLOWED_HOSTS)")

    def _cross_site(self, headers: Headers, scope) -> str | None:
        scheme = {"ws": "http", "wss": "https"}.get(scope.get("scheme", "http"), scope.get("scheme", "http"))
        own = _origin(f"{scheme}://{headers.get('host', '')}")
        own_text = f"{scheme}://{headers.get('host', '')}"
        for name in ("origin", "referer"):
            value = headers.get(name)
            if not value:
                continue
            if _origin(value) != own:
                return (f"cross-site request refused: its {name.capitalize()} {value[:200]!r} is not this "
                        f"station ({own_text}); operator actions are accepted from the station's own pages only")
            return None
        site = headers.get("sec-fetch-site")
        if site is not None and site not in ("same-origin", "none"):
            return (f"cross-site request refused: Sec-Fetch-Site is {site[:50]!r}; operator actions are "
                    "accepted from the station's own pages only")
        return None


async def _refuse(send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"x-frame-options", b"DENY"), (b"x-content-type-options", b"nosniff")]})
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
    # the logins and the failed-login limit live in this process (the station serves its API from one)
    app.state.sessions = Sessions(settings.session_hours * 3600)
    app.state.login_guard = LoginGuard(settings.login_attempts, settings.login_lockout_max_s)

    from station.api.routes import jobs as jobs_routes
    from station.api.routes import station as station_routes
    from station.web import pages

    app.include_router(jobs_routes.router, prefix="/api/v1")
    app.include_router(station_routes.router, prefix="/api/v1")
    app.include_router(pages.router)
    app.mount("/static", StaticFiles(directory=WEB / "static"), name="static")
    app.add_middleware(BodyLimit, limit=int(settings.max_upload_mb * 2**20))
    app.add_middleware(RequestGuard, settings=settings)     # the outermost: before anything is read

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
