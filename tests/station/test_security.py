"""Upload checks and operator authentication: refused with the right status, nothing written."""
from __future__ import annotations

import io
import tarfile
import zipfile
from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory, product_mesh):
    from sim.capture import simulate_capture
    from sim.rig import rig_preset

    out = tmp_path_factory.mktemp("cap") / "capture"
    simulate_capture(out, str(product_mesh), rig_preset("ci", width=160, height=120), seed=5, truth=False)
    return out


def _zip(capture: Path, extra: dict[str, bytes] | None = None, prefix: str = "capture/") -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for p in sorted(capture.rglob("*")):
            if p.is_file():
                zf.write(p, prefix + str(p.relative_to(capture)))
        for name, data in (extra or {}).items():
            zf.writestr(name, data)
    return buf.getvalue()


def _nothing_written(station) -> None:
    assert station.client.get("/api/v1/jobs").json()["total"] == 0
    assert list(station.settings.jobs_dir.iterdir()) == []
    tmp = station.settings.data_dir / "tmp"
    assert not tmp.exists() or list(tmp.iterdir()) == []


def _upload(station, data: bytes, name="capture.zip", sku="UP-1", headers=None):
    return station.client.post("/api/v1/uploads", files={"file": (name, data, "application/octet-stream")},
                               data={"sku": sku}, headers=headers or {})


def test_good_upload_is_processed(station, capture_dir):
    r = _upload(station, _zip(capture_dir))
    assert r.status_code == 201, r.text
    job = r.json()
    assert job["source"] == "upload" and job["next_stage"] == "reconstruct"
    folder = Path(station.store.get(job["id"]).folder)
    assert (folder / "capture" / "rig.json").read_bytes() == (capture_dir / "rig.json").read_bytes()
    assert len(list((folder / "capture" / "images").glob("*.png"))) == 25
    station.start_worker("process")
    done = station.wait(job["id"])
    assert done["state"] == "done" and done["timings_s"].get("capture") is None     # never captured on the rig
    assert done["report"]["stages"]["reconstruct"]["results"]["images"] == 25
    r = station.client.post(f"/api/v1/jobs/{job['id']}/rerun", json={"stage": "capture"})
    assert r.status_code == 409 and "uploaded" in r.json()["detail"]


@pytest.mark.parametrize("member", ["../../evil.txt", "/tmp/evil.txt", "capture/images/../../../evil.txt"])
def test_path_traversal_zip_is_refused(station, capture_dir, member):
    r = _upload(station, _zip(capture_dir, {member: b"owned"}))
    assert r.status_code == 400, r.text
    assert "climbs out" in r.json()["detail"] or "absolute" in r.json()["detail"]
    _nothing_written(station)
    assert not (station.settings.data_dir.parent / "evil.txt").exists() and not Path("/tmp/evil.txt").exists()


def test_tar_symlink_is_refused(station, capture_dir):
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        tf.add(capture_dir, arcname="capture")
        link = tarfile.TarInfo("capture/images/c00_t00.png")
        link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
        tf.addfile(link)
    r = _upload(station, buf.getvalue(), "capture.tgz")
    assert r.status_code == 400 and "link" in r.json()["detail"]
    _nothing_written(station)


def test_oversized_upload_is_refused(tmp_path, product_mesh, capture_dir):
    from tests.station.conftest import Station, make_settings

    st = Station(make_settings(tmp_path, product_mesh, max_upload_mb=0.05))
    try:
        r = _upload(st, _zip(capture_dir))
        assert r.status_code == 413 and "larger than" in r.json()["detail"]
        _nothing_written(st)
    finally:
        st.close()


def test_zip_bomb_is_refused(tmp_path, product_mesh, capture_dir):
    from tests.station.conftest import Station, make_settings

    st = Station(make_settings(tmp_path, product_mesh, max_unpacked_mb=1.0))
    try:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("capture/rig.json", "{}")
            zf.writestr("capture/images/c00_t00.png", b"\0" * (4 << 20))
        assert len(buf.getvalue()) < 64 << 10
        r = _upload(st, buf.getvalue())
        assert r.status_code == 413 and "unpacks to more than" in r.json()["detail"]
        _nothing_written(st)
    finally:
        st.close()


def test_non_image_file_is_refused(station, capture_dir):
    r = _upload(station, _zip(capture_dir, {"capture/images/c99_t00.png": b"#!/bin/sh\necho not an image\n"}))
    assert r.status_code == 422 and "images/c99_t00.png does not decode" in r.json()["detail"]
    _nothing_written(station)
    r = _upload(station, b"plain text, not an archive", "capture.zip")
    assert r.status_code == 415 and "neither a zip nor a tar" in r.json()["detail"]
    _nothing_written(station)
    r = _upload(station, _zip(capture_dir, {"capture/images/notes.txt": b"hello"}))
    assert r.status_code == 422 and "not an image file" in r.json()["detail"]
    _nothing_written(station)


def test_missing_rig_json_is_refused(station, tmp_path):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("images/c00_t00.png", b"x")
    r = _upload(station, buf.getvalue())
    assert r.status_code == 422 and "rig.json" in r.json()["detail"]
    _nothing_written(station)


TOKEN = "s3cret-token-of-the-tests"


def _network_station(tmp_path, product_mesh, **kw):
    from tests.station.conftest import Station, make_settings

    return Station(make_settings(tmp_path, product_mesh, host="0.0.0.0", token=TOKEN, **kw))


def test_operator_actions_need_the_token_on_a_network_bind(tmp_path, product_mesh, capture_dir):
    from tests.station.conftest import make_settings
    from station.errors import SettingsError

    with pytest.raises(SettingsError, match="token"):
        make_settings(tmp_path, product_mesh, host="0.0.0.0").check()
    st = _network_station(tmp_path, product_mesh)
    try:
        c = st.client
        for method, path, body in [("post", "/api/v1/captures", {"sku": "NET-1"}),
                                   ("delete", "/api/v1/rig/estop", None), ("post", "/api/v1/jobs/1/retry", None)]:
            r = c.request(method.upper(), path, json=body)
            assert r.status_code == 401, (path, r.text)
            assert "token" in r.json()["detail"]
        r = _upload(st, _zip(capture_dir))
        assert r.status_code == 401
        r = c.post("/api/v1/captures", json={"sku": "NET-1"}, headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 401
        _nothing_written(st)
        assert st.store.flag("estop") is None
        assert c.get("/api/v1/jobs").status_code == 200                # reading needs no login
        r = c.post("/api/v1/captures", json={"sku": "NET-1"}, headers={"Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 202
        assert c.post("/login", data={"token": "nope"}).status_code == 401
        r = c.post("/login", data={"token": TOKEN}, follow_redirects=False)
        assert r.status_code == 303 and "station_session=" in r.headers["set-cookie"]
        assert "httponly" in r.headers["set-cookie"].lower()
        assert c.post("/api/v1/captures", json={"sku": "NET-2"}).status_code == 202    # the login cookie
    finally:
        st.close()


# ------------------------------------------------------------------------------ the e-stop
def test_estop_is_never_refused_but_clearing_it_needs_an_operator(tmp_path, product_mesh):
    st = _network_station(tmp_path, product_mesh)
    try:
        c = st.client
        r = c.post("/api/v1/rig/estop", json={"reason": "smoke"})            # no login, no token
        assert r.status_code == 200, r.text
        assert st.store.flag("estop")["reason"] == "smoke"
        # from another site, with a body that is not JSON, under a name the station does not know
        for headers, body in [({"Origin": "http://elsewhere.example"}, b"reason=x"),
                              ({"Referer": "http://localhost:9999/page", "Sec-Fetch-Site": "cross-site"}, b""),
                              ({"Host": "rebind.attacker.example", "Content-Type": "text/plain"}, b"{not json"),
                              ({"Authorization": "Bearer wrong"}, b"")]:
            st.store.set_flag("estop", None)
            r = c.post("/api/v1/rig/estop", content=body, headers=headers)
            assert r.status_code == 200, (headers, r.text)
            assert st.store.flag("estop") is not None and r.json()["estop"]["reason"] == "operator"
        assert c.delete("/api/v1/rig/estop").status_code == 401
        assert c.delete("/api/v1/rig/estop", headers={"Authorization": f"Bearer {TOKEN}",
                                                      "Origin": "http://elsewhere.example"}).status_code == 403
        assert st.store.flag("estop") is not None
        assert c.delete("/api/v1/rig/estop", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
        assert st.store.flag("estop") is None
    finally:
        st.close()


# ------------------------------------------------------------------------------ cross-site requests
def test_cross_site_requests_are_refused(station):
    c = station.client
    job = c.post("/api/v1/captures", json={"sku": "CS-1"}).json()["id"]
    station.store.update(job, state="failed", error="test")
    csv = {"file": ("skus.csv", b"sku,name\nEVIL-1,planted\n", "text/csv")}
    other = "http://localhost:9999"
    for headers in [{"Origin": other}, {"Origin": "null"}, {"Referer": other + "/attack.html"},
                    {"Origin": "https://testserver"}, {"Sec-Fetch-Site": "same-site"}]:
        r = c.post(f"/api/v1/jobs/{job}/retry", headers=headers)
        assert r.status_code == 403 and "cross-site" in r.json()["detail"], (headers, r.text)
        r = c.post("/api/v1/skus/import", files=csv, headers=headers)
        assert r.status_code == 403, (headers, r.text)
    assert c.post("/api/v1/captures", json={"sku": "CS-2"}, headers={"Origin": other}).status_code == 403
    assert station.store.get(job).state == "failed" and station.store.worklist() == []
    assert c.get("/api/v1/jobs").json()["total"] == 1
    # the station's own pages, and clients that are not browsers (no Origin, no Referer)
    assert c.post("/api/v1/skus/import", files=csv, headers={"Origin": "http://testserver"}).status_code == 200
    assert c.post("/api/v1/skus/import", files=csv, headers={"Referer": "http://testserver/"}).status_code == 200
    r = c.post(f"/api/v1/jobs/{job}/retry", headers={"Sec-Fetch-Site": "same-origin", "Origin": "http://testserver"})
    assert r.status_code == 200 and r.json()["state"] == "queued"
    assert c.post("/api/v1/captures", json={"sku": "CS-3"}).status_code == 202


@pytest.mark.parametrize("base", ["http://127.0.0.1:8123", "http://localhost:8123", "http://[::1]:8123"])
def test_the_station_own_origin_is_accepted(station, base):
    from fastapi.testclient import TestClient

    with TestClient(station.app, base_url=base) as c:
        assert c.post("/api/v1/captures", json={"sku": "OWN-1"}, headers={"Origin": base}).status_code == 202
        r = c.post("/api/v1/captures", json={"sku": "OWN-2"}, headers={"Origin": base.replace("8123", "8124")})
        assert r.status_code == 403
        assert c.post("/login", data={"token": "x"}, headers={"Origin": base}).status_code == 401


def test_host_allow_list(station, tmp_path, product_mesh):
    from fastapi.testclient import TestClient

    from tests.station.conftest import Station, make_settings

    c = station.client
    evil = {"Host": "rebind.attacker.example"}
    r = c.post("/api/v1/captures", json={"sku": "X"}, headers=evil)
    assert r.status_code == 400 and "allowed_hosts" in r.json()["detail"]
    assert c.get("/", headers=evil).status_code == 400
    assert c.get("/api/v1/jobs", headers={"Host": "rebind.attacker.example:8000"}).status_code == 400
    assert c.get("/api/v1/jobs").json()["total"] == 0
    for host in ("localhost", "localhost:8000", "127.0.0.1:8000", "[::1]:8000", "LOCALHOST."):
        assert c.get("/api/v1/health", headers={"Host": host}).status_code == 200, host
    for host in ("192.168.7.7:8000", "[fe80::1]", "10.1.2.3"):          # addresses cannot be rebound
        assert c.get("/api/v1/health", headers={"Host": host}).status_code == 200, host
    with TestClient(station.app, base_url="http://station-7:8000") as direct:      # the name it arrived at
        assert direct.get("/api/v1/health").status_code == 200
    st = Station(make_settings(tmp_path / "b", product_mesh, allowed_hosts=["station.lan"]))
    try:
        assert st.client.get("/api/v1/health", headers={"Host": "station.lan:8000"}).status_code == 200
        assert st.client.get("/api/v1/health", headers={"Host": "localhost"}).status_code == 400
        assert st.client.get("/api/v1/health", headers={"Host": "rebind.attacker.example"}).status_code == 400
    finally:
        st.close()


def test_pages_forbid_framing_and_foreign_scripts(station):
    import base64
    import hashlib
    import re

    c = station.client
    job = c.post("/api/v1/captures", json={"sku": "CSP-1"}).json()["id"]
    for path in ("/", f"/jobs/{job}", "/login"):
        r = c.get(path)
        assert r.status_code == 200
        assert r.headers["x-frame-options"] == "DENY" and r.headers["x-content-type-options"] == "nosniff"
        csp = dict(d.strip().split(" ", 1) for d in r.headers["content-security-policy"].split(";"))
        assert csp["frame-ancestors"] == "'none'" and csp["object-src"] == "'none'"
        assert csp["script-src"].split()[0] == "'self'" and "unsafe-inline" not in csp["script-src"]
        assert "unsafe" not in csp["style-src"]
        # every inline script of the page is allowed by its hash; no inline handlers or styles
        for body in re.findall(r"<script\b[^>]*>(.*?)</script>", r.text, re.S):
            if body.strip():
                digest = base64.b64encode(hashlib.sha256(body.encode()).digest()).decode()
                assert f"'sha256-{digest}'" in csp["script-src"], body
        assert not re.search(r"<[^>]+\s(on[a-z]+|style)\s*=", r.text), path
    assert "frame-ancestors 'none'" in c.get("/api/v1/docs").headers["content-security-policy"]


# ------------------------------------------------------------------------------ login
def test_short_tokens_are_refused_at_start(tmp_path, product_mesh):
    from station.config import MIN_TOKEN_LENGTH
    from station.errors import SettingsError
    from tests.station.conftest import make_settings

    assert MIN_TOKEN_LENGTH >= 16
    for bad in ("x", "s3cret-token", " " * 20 + "abc"):
        with pytest.raises(SettingsError, match=f"at least {MIN_TOKEN_LENGTH}"):
            make_settings(tmp_path, product_mesh, host="0.0.0.0", token=bad).check()
    make_settings(tmp_path, product_mesh, host="0.0.0.0", token="x" * MIN_TOKEN_LENGTH).check()


def test_failed_logins_are_limited_per_address(tmp_path, product_mesh):
    from fastapi.testclient import TestClient

    st = _network_station(tmp_path, product_mesh, login_attempts=3, login_lockout_max_s=60)
    now = [1000.0]
    st.app.state.login_guard.clock = lambda: now[0]
    try:
        c = st.client
        for _ in range(2):
            assert c.post("/login", data={"token": "wrong-" + "x" * 20}).status_code == 401
        r = c.post("/login", data={"token": "wrong"})                 # the third failure starts the wait
        assert r.status_code == 401 and r.headers["retry-after"] == "1"
        r = c.post("/login", data={"token": TOKEN})                  # even the right token waits
        assert r.status_code == 429 and r.headers["retry-after"] == "1" and "try again" in r.text
        auth = {"Authorization": f"Bearer {TOKEN}"}
        r = c.post("/api/v1/captures", json={"sku": "RL-1"}, headers=auth)
        assert r.status_code == 429 and r.headers["retry-after"] == "1"
        with TestClient(st.app, client=("10.0.0.2", 4321)) as other:          # another address is not held up
            assert other.post("/api/v1/captures", json={"sku": "RL-1"}, headers=auth).status_code == 202
        now[0] += 1.5
        r = c.post("/api/v1/captures", json={"sku": "RL-2"}, headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 401 and r.headers["retry-after"] == "2"          # twice as long
        for wait in (2, 4, 8, 16, 32, 60, 60):
            now[0] += wait + 0.1
            assert c.post("/login", data={"token": "wrong"}).headers["retry-after"] == str(min(2 * wait, 60))
        assert c.post("/login", data={"token": TOKEN}).status_code == 429
        now[0] += 61
        assert c.post("/login", data={"token": TOKEN}, follow_redirects=False).status_code == 303
        assert c.post("/login", data={"token": "wrong"}).status_code == 401      # a success starts afresh
        assert c.post("/login", data={"token": "wrong"}).status_code == 401
    finally:
        st.close()


def test_the_login_cookie_is_a_session_not_the_token(tmp_path, product_mesh):
    from fastapi.testclient import TestClient

    st = _network_station(tmp_path, product_mesh, trusted_proxies=["10.0.0.1"])
    try:
        c = st.client
        r = c.post("/login", data={"token": TOKEN}, follow_redirects=False)
        cookie = r.headers["set-cookie"]
        sid = c.cookies["station_session"]
        assert TOKEN not in cookie and len(sid) >= 32
        assert "samesite=strict" in cookie.lower() and "httponly" in cookie.lower()
        assert "secure" not in cookie.lower()                          # plain http
        assert c.post("/api/v1/captures", json={"sku": "S-1"}).status_code == 202
        page = c.get("/").text                                         # logged in: a log-out button, no log-in link
        assert 'action="/logout"' in page and 'href="/login"' not in page
        with TestClient(st.app, cookies={"station_session": "forged-" + sid[7:]}) as forged:
            assert 'href="/login"' in forged.get("/").text and 'action="/logout"' not in forged.get("/").text
            assert forged.post("/api/v1/captures", json={"sku": "S-1"}).status_code == 401
        r = c.post("/logout", follow_redirects=False)                  # logout ends the session here
        assert r.status_code == 303 and 'station_session=""' in r.headers["set-cookie"]
        with TestClient(st.app, cookies={"station_session": sid}) as replay:
            assert replay.post("/api/v1/captures", json={"sku": "S-2"}).status_code == 401
        with TestClient(st.app, cookies={"station_token": TOKEN}) as old:     # the token is no cookie
            assert old.post("/api/v1/captures", json={"sku": "S-2"}).status_code == 401
        with TestClient(st.app, base_url="https://testserver") as tls:
            assert "secure" in tls.post("/login", data={"token": TOKEN}, follow_redirects=False).headers[
                "set-cookie"].lower()
        proxied = {"X-Forwarded-Proto": "https", "X-Forwarded-For": "192.168.9.9"}
        with TestClient(st.app, client=("10.0.0.1", 5555)) as proxy:            # a trusted proxy
            r = proxy.post("/login", data={"token": TOKEN}, headers=proxied, follow_redirects=False)
            assert "secure" in r.headers["set-cookie"].lower()
        with TestClient(st.app, client=("10.0.0.9", 5555)) as liar:              # anyone else is not believed
            r = liar.post("/login", data={"token": TOKEN}, headers=proxied, follow_redirects=False)
            assert "secure" not in r.headers["set-cookie"].lower()
    finally:
        st.close()


# ------------------------------------------------------------------------------ image sizes
def _png_header(w: int, h: int) -> bytes:
    """The start of a PNG of w x h pixels: signature, IHDR and a bit of image data."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * (1 + 3 * w) * 64)))


def test_huge_images_are_refused_from_their_header(station, capture_dir, monkeypatch):
    import cv2

    def no_decode(*a, **k):
        raise AssertionError("an image was decoded")

    monkeypatch.setattr(cv2, "imdecode", no_decode)
    r = _upload(station, _zip(capture_dir, {"capture/images/c99_t00.png": _png_header(20000, 20000)}))
    assert r.status_code == 413, r.text
    msg = r.json()["detail"]
    assert "images/c99_t00.png" in msg and "20000x20000" in msg and "100 megapixels" in msg
    assert "max_image_megapixels" in msg
    _nothing_written(station)
    jpeg = (b"\xff\xd8\xff\xe0\x00\x10JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00"
            b"\xff\xc0\x00\x11\x08\x4e\x20\x4e\x20\x03\x01\x22\x00\x02\x11\x01\x03\x11\x01")
    r = _upload(station, _zip(capture_dir, {"capture/images/c99_t00.jpg": jpeg}))
    assert r.status_code == 413 and "c99_t00.jpg is 20000x20000" in r.json()["detail"]
    _nothing_written(station)


def test_pixel_limits_are_settings(tmp_path, product_mesh, capture_dir):
    from tests.station.conftest import Station, make_settings

    # 25 images of 160 x 120 = 0.48 megapixels
    st = Station(make_settings(tmp_path, product_mesh, max_capture_megapixels=0.4, max_image_megapixels=0.02))
    try:
        r = _upload(st, _zip(capture_dir))
        assert r.status_code == 413 and "0.4 megapixels in all (max_capture_megapixels" in r.json()["detail"]
        _nothing_written(st)
        st.settings.max_image_megapixels = 0.01
        r = _upload(st, _zip(capture_dir))
        assert r.status_code == 413 and "160x120" in r.json()["detail"]
        assert "0.01 megapixels per image" in r.json()["detail"]
        _nothing_written(st)
        st.settings.max_image_megapixels, st.settings.max_capture_megapixels = 0.02, 0.5
        assert _upload(st, _zip(capture_dir)).status_code == 201
    finally:
        st.close()
