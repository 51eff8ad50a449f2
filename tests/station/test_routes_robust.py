"""Every route with every kind of bad path parameter and integer query parameter: huge and
negative numbers, NUL bytes, '..', very long strings. The answer is a 4xx, never a 500, and
the connection stays usable."""
from __future__ import annotations

import re
from typing import get_args
from urllib.parse import quote

import pytest

BAD_VALUES = [
    "1180591620717411303424", str(2**63), str(2**63 - 1), str(2**64 + 1), "-1", "-9223372036854775809", "0",
    "1e400", "nan", "-inf", "1.5", "%00", "1%00", "rig.json%00.png", "..", "../..", "%2e%2e/%2e%2e/etc/passwd",
    "a" * 5000, "/".join(["b" * 300] * 3), "x/" * 3000, "%ff%fe", " ", "%20", "\u00e9" * 200,
]
BAD_INTS = ["1180591620717411303424", str(2**63), "-1", "-9223372036854775809", "1e400", "nan",
            "99999999999999999999999"]
#: bodies that are valid, so that the handler runs with the bad parameter
BODIES = {"/rerun": {"stage": "reconstruct"}, "/override": {"archetype": "040101"},
          "/review": {"decision": "approve"}}
#: query parameters a route needs to answer at all (the event stream ends)
BASE_QUERY = {"/api/v1/events": {"max_s": "0.05"}}


def _routes(app):
    """(method, path, path parameters, number query parameters) of every route of the app,
    those of the included routers too (newer FastAPI keeps them as included-router entries)."""
    from starlette.routing import Mount

    for r in app.routes:
        if isinstance(r, Mount):
            yield "GET", r.path + "/{path}", ["path"], []
            continue
        for route in (r.effective_route_contexts() if hasattr(r, "effective_route_contexts") else [r]):
            dep = getattr(route, "dependant", None)
            if dep is None:
                continue
            nums = [q.name for q in dep.query_params
                    if {int, float} & {q.field_info.annotation, *get_args(q.field_info.annotation)}]
            for m in sorted(route.methods or ()):
                yield m, route.path, [q.name for q in dep.path_params], nums


def _fill(path: str, values: dict[str, str]) -> str:
    return re.sub(r"\{(\w+)(:\w+)?\}", lambda m: values.get(m.group(1), "1"), path)


def _body(path: str):
    for suffix, body in BODIES.items():
        if path.endswith(suffix):
            return body
    return None


@pytest.fixture
def client(station):
    from fastapi.testclient import TestClient

    r = station.client.post("/api/v1/captures", json={"sku": "ROB-1"})      # job 1, with its folder
    assert r.status_code == 202
    with TestClient(station.app, raise_server_exceptions=False) as c:
        yield c


def _check(c, method, url, body, seen):
    r = c.request(method, url, json=body)
    seen.append((method, url[:80], r.status_code))
    assert r.status_code < 500, (method, url[:200], r.status_code, r.text[:300])
    return r


def test_no_parameter_gives_a_server_error(client, station):
    seen: list = []
    routes = list(_routes(station.app))
    assert any("{job_id}" in p for _, p, _, _ in routes) and any(p.startswith("/static") for _, p, _, _ in routes)
    for method, path, params, ints in routes:
        if method == "POST" and path == "/api/v1/captures":
            continue                                 # no parameters; creating jobs tests nothing here
        base = BASE_QUERY.get(path, {})
        for name in params:
            for v in BAD_VALUES:
                raw = v if "%" in v else quote(v, safe="/")
                url = _fill(path, {name: raw})
                if base:
                    url += "?" + "&".join(f"{k}={x}" for k, x in base.items())
                _check(client, method, url, _body(path), seen)
        for name in ints:
            for v in BAD_INTS:
                q = {**base, name: v}
                url = _fill(path, {}) + "?" + "&".join(f"{k}={x}" for k, x in q.items())
                _check(client, method, url, _body(path), seen)
    # the values the issue named, by their answers
    for url in ["/api/v1/jobs/1180591620717411303424", "/api/v1/jobs/1180591620717411303424/files/x",
                "/jobs/1180591620717411303424", f"/api/v1/jobs?offset={2**70}",
                "/api/v1/jobs/1/files/capture/rig.json%00.png"]:
        assert client.get(url).status_code in (404, 422), url
    assert client.post("/api/v1/jobs/1180591620717411303424/retry").status_code in (404, 422)
    assert client.get(f"/api/v1/jobs/{2**63 - 1}").status_code == 404
    assert client.get("/api/v1/jobs/1/files/job.json").status_code == 200          # still serving
    assert len(seen) > 300


def test_the_connection_survives_a_bad_request(station):
    """Over real HTTP: a bad id is answered and the next request on the same connection works."""
    import httpx

    from tests.station.conftest import served

    with served(station.app) as url, httpx.Client(base_url=url, timeout=10) as c:
        for bad in ("/api/v1/jobs/1180591620717411303424", f"/api/v1/jobs?offset={2**70}",
                    "/jobs/1180591620717411303424", "/api/v1/jobs/1/files/rig.json%00.png"):
            assert c.get(bad).status_code in (404, 422), bad
            assert c.get("/api/v1/health").status_code == 200
