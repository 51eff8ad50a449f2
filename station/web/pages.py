"""Dashboard pages: the queue (/), a job (/jobs/{id}), the login (/login)."""
from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Form, HTTPException, Request
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.templating import Jinja2Templates

from station.api.deps import TOKEN_COOKIE, SettingsDep, StagesDep, StoreDep, presented_token, token_ok

router = APIRouter(include_in_schema=False)
templates = Jinja2Templates(directory=str(Path(__file__).parent / "templates"))


def _ctx(request: Request, settings, **kw) -> dict:
    needs_login = not settings.loopback and not token_ok(settings, presented_token(request))
    return {"request": request, "simulated": settings.simulated, "needs_login": needs_login, **kw}


@router.get("/", response_class=HTMLResponse)
def queue_page(request: Request, settings: SettingsDep, stages: StagesDep):
    return templates.TemplateResponse(request, "queue.html", _ctx(request, settings, stages=[s.name for s in stages]))


@router.get("/jobs/{job_id}", response_class=HTMLResponse)
def job_page(job_id: int, request: Request, settings: SettingsDep, store: StoreDep, stages: StagesDep):
    job = store.get(job_id)
    if job is None:
        raise HTTPException(404, f"job {job_id} does not exist")
    return templates.TemplateResponse(request, "job.html", _ctx(request, settings, job=job.public(),
                                                                   stages=[s.name for s in stages],
                                                                   remodel=any(s.remodel for s in stages)))


@router.get("/login", response_class=HTMLResponse)
def login_page(request: Request, settings: SettingsDep, error: str = ""):
    return templates.TemplateResponse(request, "login.html", _ctx(request, settings, error=error))


@router.post("/login")
def login(request: Request, settings: SettingsDep, token: str = Form(...)):
    if not token_ok(settings, token):
        return templates.TemplateResponse(request, "login.html", _ctx(request, settings, error="wrong token"),
                                          status_code=401)
    resp = RedirectResponse("/", status_code=303)
    resp.set_cookie(TOKEN_COOKIE, token, httponly=True, samesite="strict", max_age=12 * 3600)
    return resp


@router.post("/logout")
def logout():
    resp = RedirectResponse("/", status_code=303)
    resp.delete_cookie(TOKEN_COOKIE)
    return resp
