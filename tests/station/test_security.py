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


def test_operator_actions_need_the_token_on_a_network_bind(tmp_path, product_mesh, capture_dir):
    from tests.station.conftest import Station, make_settings
    from station.errors import SettingsError

    with pytest.raises(SettingsError, match="token"):
        make_settings(tmp_path, product_mesh, host="0.0.0.0").check()
    st = Station(make_settings(tmp_path, product_mesh, host="0.0.0.0", token="s3cret-token"))
    try:
        c = st.client
        for method, path, body in [("post", "/api/v1/captures", {"sku": "NET-1"}), ("post", "/api/v1/rig/estop", {}),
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
        r = c.post("/api/v1/captures", json={"sku": "NET-1"}, headers={"Authorization": "Bearer s3cret-token"})
        assert r.status_code == 202
        assert c.post("/login", data={"token": "nope"}).status_code == 401
        r = c.post("/login", data={"token": "s3cret-token"}, follow_redirects=False)
        assert r.status_code == 303 and "station_token" in r.headers["set-cookie"]
        assert "httponly" in r.headers["set-cookie"].lower()
        assert c.post("/api/v1/captures", json={"sku": "NET-2"}).status_code == 202    # the login cookie
    finally:
        st.close()
