"""Fixtures: settings on a temporary data folder, the app, and a worker thread on the simulated rig."""
from __future__ import annotations

import threading
import time

import pytest
import trimesh
from fastapi.testclient import TestClient

FAKE_STAGES = "tests.station.fakestages:STAGES"


@pytest.fixture(scope="session")
def product_mesh(tmp_path_factory):
    p = tmp_path_factory.mktemp("product") / "cylinder.ply"
    trimesh.creation.cylinder(radius=40, height=120, sections=48).export(p)
    return p


def make_settings(tmp_path, product_mesh, **kw):
    from station.config import load_settings

    base = dict(data_dir=tmp_path / "data", stages=FAKE_STAGES, poll_s=0.05, lease_s=2.0, health_s=0.5,
                sim={"preset": "ci", "width": 320, "height": 240, "product": str(product_mesh), "image_timeout_s": 2.0,
                     "truth": False})
    base.update(kw)
    return load_settings(None, **base)


@pytest.fixture
def settings(tmp_path, product_mesh, monkeypatch):
    for var in ("STATION_TOKEN", "STATION_HOST", "STATION_DATA_DIR", "STATION_DATABASE_URL"):
        monkeypatch.delenv(var, raising=False)
    return make_settings(tmp_path, product_mesh)


class Station:
    """The app, a test client and (started on demand) an in-process worker."""

    def __init__(self, settings):
        from station.app import create_app

        self.settings = settings
        self.app = create_app(settings)
        self.store = self.app.state.store
        self.client = TestClient(self.app)
        self.stop = threading.Event()
        self.threads: list[threading.Thread] = []
        self.workers = []

    def start_worker(self, role: str = "all"):
        from station.worker import Worker

        w = Worker(self.settings, self.store, role)
        t = threading.Thread(target=w.run, args=(self.stop,), daemon=True)
        t.start()
        self.workers.append(w)
        self.threads.append(t)
        return w

    def wait(self, job_id: int, states=("done", "needs_review", "failed"), timeout: float = 60.0) -> dict:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            j = self.client.get(f"/api/v1/jobs/{job_id}").json()
            if j["state"] in states:
                return j
            time.sleep(0.05)
        raise AssertionError(f"job {job_id} still {j['state']} after {timeout} s: {j}")

    def close(self):
        self.stop.set()
        for t in self.threads:
            t.join(timeout=30)
        from station.rig import close_backend

        close_backend()
        self.client.close()
        self.store.close()


@pytest.fixture
def station(settings):
    st = Station(settings)
    yield st
    st.close()


class served:
    """``with served(app) as url:`` the app on a free loopback port under uvicorn (a thread)."""

    def __init__(self, app, wait_s: float = 20.0):
        import socket

        import uvicorn

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning"))
        self.wait_s = wait_s

    def __enter__(self) -> str:
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        t_end = time.monotonic() + self.wait_s
        while not self.server.started and time.monotonic() < t_end:
            time.sleep(0.02)
        return f"http://127.0.0.1:{self.port}"

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)
