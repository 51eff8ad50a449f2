"""Dashboard pages: the queue (/), a job (/jobs/{id}), the login (/login)."""
from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Form, HTTPException, Request
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.templating import Jinja2Templates

from station.api.deps import SESSION_COOKIE, JobId, SettingsDep, StagesDep, StoreDep, check_login, is_operator

router = APIRouter(include_in_schema=False)
templates = Jinja2Templates(directory=str(Path(__file__).parent / "templates"))


def _ctx(request: Request, settings, **kw) -> dict:
    needs_login = not is_operator(request, settings)
    logged_in = not settings.loopback and not needs_login
    return {"request": request, "simulated": settings.simulated, "needs_login": needs_login,
            "logged_in": logged_in, **kw}


@router.get("/", response_class=HTMLResponse)
def queue_page(request: Request, settings: SettingsDep, stages: StagesDep):
    return templates.TemplateResponse(request, "queue.html", _ctx(request, settings, stages=[s.name for s in stages]))


@router.get("/jobs/{job_id}", response_class=HTMLResponse)
def job_page(job_id: JobId, request: Request, settings: SettingsDep, store: StoreDep, stages: StagesDep):
    job = store.get(job_id)
    if job is None:
        raise HTTPException(404, f"job {job_id} does not exist")
    return templates.TemplateResponse(request, "job.html", _ctx(request, settings, job=job.public(),
                                                                   stages=[s.name for s in stages],
                                                                   remodel=any(s.remodel for s in stages)))


@router.get("/login", response_class=HTMLResponse)
def login_page(request: Request, settings: SettingsDep, error: str = ""):
    return templates.TemplateResponse(request, "login.html", _ctx(request, settings, error=error[:200]))


@router.post("/login")
def login(request: Request, settings: SettingsDep, token: str = Form(..., max_length=4096)):
    """Check the token (within the failed-login limit) and start a session: the cookie holds a
    random session id, never the token."""
    try:
        check_login(request, settings, token)
    except HTTPException as exc:
        error = "wrong token" if exc.status_code == 401 else exc.detail
        return templates.TemplateResponse(request, "login.html", _ctx(request, settings, error=error),
                                          status_code=exc.status_code,
                                          headers={k: v for k, v in (exc.headers or {}).items() if k == "Retry-After"})
    resp = RedirectResponse("/", status_code=303)
    resp.set_cookie(SESSION_COOKIE, request.app.state.sessions.new(), httponly=True, samesite="strict",
                    secure=request.url.scheme == "https", path="/", max_age=int(settings.session_hours * 3600))
    return resp


@router.post("/logout")
def logout(request: Request):
    request.app.state.sessions.drop(request.cookies.get(SESSION_COOKIE))
    resp = RedirectResponse("/", status_code=303)
    resp.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict",
                       secure=request.url.scheme == "https")
    return resp
