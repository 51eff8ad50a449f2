"""Typed dependencies of the routes: the settings, the store, the stages, the parameter types
of the paths, and the operator check (token, dashboard sessions, the failed-login limit)."""
from __future__ import annotations

import hashlib
import math
import secrets
import threading
import time
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Query, Request
from pydantic import AfterValidator

from station.config import Settings
from station.db import Store
from station.stages import Stage

#: The dashboard's login cookie: a random session id (the token itself never leaves the login form).
SESSION_COOKIE = "station_session"


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_store(request: Request) -> Store:
    return request.app.state.store


def get_stages(request: Request) -> list[Stage]:
    return request.app.state.stages


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[Store, Depends(get_store)]
StagesDep = Annotated[list[Stage], Depends(get_stages)]

# ---------------------------------------------------------------------- parameter types
#: Ids are SQLite integers: larger values are refused (422) before they reach the database.
MAX_ID = 2**63 - 1
JobId = Annotated[int, Path(ge=1, le=MAX_ID, description="Job id.")]
Offset = Annotated[int, Query(ge=0, le=2**62, description="Skip this many jobs.")]


def _relative_file(v: str) -> str:
    parts = v.split("/")
    if "\x00" in v:
        raise ValueError("a file path cannot hold a NUL character")
    if any(len(p.encode()) > 255 for p in parts):
        raise ValueError("a file name is longer than 255 bytes")
    return v


#: A file inside a job folder: no NUL, names of at most 255 bytes, 1024 characters in all
#: (whether it stays inside the folder is checked against the disk).
JobFilePath = Annotated[str, Path(min_length=1, max_length=1024, description="Path inside the job folder."),
                        AfterValidator(_relative_file)]


# ---------------------------------------------------------------------- authentication
class LoginGuard:
    """Failed logins and wrong API tokens per client address: the first ``free`` failures
    cost nothing, then each failure locks the address out for twice as long as the last one
    (1 s, 2 s, 4 s, ... up to ``max_s``). Kept in this process's memory (the station serves
    its API from one process); forgotten after a quiet ``max_s`` or a successful login."""

    MAX_ADDRESSES = 10000

    def __init__(self, free: int, max_s: float, clock=time.monotonic):
        self.free, self.max_s, self.clock = free, max_s, clock
        self._lock = threading.Lock()
        self._state: dict[str, tuple[int, float, float]] = {}    # address -> failures, locked until, last failure

    def retry_after(self, addr: str) -> float:
        """Seconds ``addr`` must still wait (0: it may try)."""
        with self._lock:
            st = self._state.get(addr)
            if st is None:
                return 0.0
            return max(0.0, st[1] - self.clock())

    def failure(self, addr: str) -> float:
        """Record a failure; returns the lockout it starts (0 while failures are still free)."""
        now = self.clock()
        with self._lock:
            n, _, last = self._state.get(addr, (0, 0.0, now))
            if now - last > 2 * self.max_s:     # a quiet while: start afresh
                n = 0
            n += 1
            wait = min(self.max_s, 2.0 ** (n - self.free)) if n >= self.free else 0.0
            self._state[addr] = (n, now + wait, now)
            if len(self._state) > self.MAX_ADDRESSES:
                self._prune(now)
            return wait

    def success(self, addr: str) -> None:
        with self._lock:
            self._state.pop(addr, None)

    def _prune(self, now: float) -> None:
        for a in [a for a, (_, until, last) in self._state.items() if until <= now and now - last > 2 * self.max_s]:
            del self._state[a]
        while len(self._state) > self.MAX_ADDRESSES:            # the oldest go first
            del self._state[min(self._state, key=lambda a: self._state[a][2])]


class Sessions:
    """Dashboard logins: random session ids with an expiry, kept in this process's memory
    (one API process serves the station; a restart logs everyone out). Only a hash of each id
    is stored."""

    MAX_SESSIONS = 1000

    def __init__(self, ttl_s: float, clock=time.time):
        self.ttl_s, self.clock = ttl_s, clock
        self._lock = threading.Lock()
        self._expiry: dict[str, float] = {}

    @staticmethod
    def _key(sid: str) -> str:
        return hashlib.sha256(sid.encode("utf-8", "replace")).hexdigest()

    def new(self) -> str:
        sid = secrets.token_urlsafe(32)
        now = self.clock()
        with self._lock:
            for k in [k for k, t in self._expiry.items() if t <= now]:
                del self._expiry[k]
            while len(self._expiry) >= self.MAX_SESSIONS:
                del self._expiry[min(self._expiry, key=self._expiry.get)]
            self._expiry[self._key(sid)] = now + self.ttl_s
        return sid

    def valid(self, sid: str | None) -> bool:
        if not sid:
            return False
        with self._lock:
            t = self._expiry.get(self._key(sid))
            return t is not None and t > self.clock()

    def drop(self, sid: str | None) -> None:
        if sid:
            with self._lock:
                self._expiry.pop(self._key(sid), None)


def client_address(request: Request) -> str:
    return request.client.host if request.client else "unknown"


def header_token(request: Request) -> str | None:
    """The token an API client sent (Authorization: Bearer, or X-Station-Token)."""
    auth = request.headers.get("authorization", "")
    if auth[:7].lower() == "bearer ":
        return auth[7:].strip()
    return request.headers.get("x-station-token")


def token_ok(settings: Settings, token: str | None) -> bool:
    if settings.token is None or token is None:
        return False
    return secrets.compare_digest(token.encode("utf-8", "replace"), settings.token.get_secret_value().encode())


def has_session(request: Request) -> bool:
    return request.app.state.sessions.valid(request.cookies.get(SESSION_COOKIE))


def is_operator(request: Request, settings: Settings) -> bool:
    """Whether this request may act (no side effect: the failed-login limit is not touched)."""
    return settings.loopback or has_session(request) or token_ok(settings, header_token(request))


def too_many(wait: float) -> HTTPException:
    s = max(1, math.ceil(wait))
    return HTTPException(429, f"too many failed logins from this address: try again in {s} s",
                         headers={"Retry-After": str(s)})


def check_login(request: Request, settings: Settings, token: str | None) -> None:
    """The failed-login limit around one token check: 429 while the client address waits, 401
    (counted) for a wrong token."""
    guard: LoginGuard = request.app.state.login_guard
    addr = client_address(request)
    wait = guard.retry_after(addr)
    if wait > 0:
        raise too_many(wait)
    if token_ok(settings, token):
        guard.success(addr)
        return
    wait = guard.failure(addr)
    headers = {"WWW-Authenticate": "Bearer"}
    if wait:
        headers["Retry-After"] = str(math.ceil(wait))
    raise HTTPException(401, "operator action: the station token is wrong", headers=headers)


def require_operator(request: Request, settings: SettingsDep) -> None:
    """Operator actions: free on a loopback bind, otherwise a dashboard login or the station token."""
    if settings.loopback or has_session(request):
        return
    token = header_token(request)
    if token is None:
        raise HTTPException(401, "operator action: log in or send the station token "
                                 "(Authorization: Bearer <token>)", headers={"WWW-Authenticate": "Bearer"})
    check_login(request, settings, token)


OperatorDep = Depends(require_operator)
