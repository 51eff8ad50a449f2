"""Typed dependencies of the routes: the settings, the store, the stages, the operator check."""
from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, Request

from station.config import Settings
from station.db import Store
from station.stages import Stage

TOKEN_COOKIE = "station_token"


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_store(request: Request) -> Store:
    return request.app.state.store


def get_stages(request: Request) -> list[Stage]:
    return request.app.state.stages


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[Store, Depends(get_store)]
StagesDep = Annotated[list[Stage], Depends(get_stages)]


def presented_token(request: Request) -> str | None:
    auth = request.headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    return request.headers.get("x-station-token") or request.cookies.get(TOKEN_COOKIE)


def token_ok(settings: Settings, token: str | None) -> bool:
    if settings.token is None:
        return False
    return token is not None and secrets.compare_digest(token.encode(), settings.token.get_secret_value().encode())


def require_operator(request: Request, settings: SettingsDep) -> None:
    """Operator actions: free on a loopback bind, otherwise they need the station token."""
    if settings.loopback:
        return
    if not token_ok(settings, presented_token(request)):
        raise HTTPException(401, "operator action: log in or send the station token "
                                 "(Authorization: Bearer <token>)", headers={"WWW-Authenticate": "Bearer"})


OperatorDep = Depends(require_operator)
