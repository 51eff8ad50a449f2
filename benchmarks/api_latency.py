"""API latency of the station service over real HTTP (uvicorn, SQLite).

0. A small queue: ``station serve`` in its own process (the tests' quick stages, no workers),
   three queued jobs; p50 / p95 of ``GET /api/v1/jobs``, ``GET /api/v1/jobs/{id}``, ``GET /``
   and the job page, printed as a table (``--queued-only``: this one alone).
1. Listing 1,000 jobs: a database of 1,000 jobs, ``GET /api/v1/jobs?limit=1000`` (and the
   dashboard's default page of 100, one job, the queue page), median / p95 of N requests.
2. Responsiveness while a job processes: ``station serve`` (its capture worker and one
   processing worker as child processes, the whole pipeline on the simulated rig) captures a
   product; the API is polled every 0.1 s while the job runs, and the latencies are compared
   with the idle ones.

    .venv/bin/python benchmarks/api_latency.py [--requests 50] [--no-process] [--queued-only]
"""
from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def timed(client: httpx.Client, url: str, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        r = client.get(url)
        out.append((time.perf_counter() - t0) * 1000)
        r.raise_for_status()
    return out


def summary(ms: list[float]) -> str:
    ms = sorted(ms)
    p95 = ms[min(len(ms) - 1, int(round(0.95 * (len(ms) - 1))))]
    return f"median {statistics.median(ms):7.2f} ms   p95 {p95:7.2f} ms   max {ms[-1]:7.2f} ms   (n={len(ms)})"


def percentile(ms: list[float], q: float) -> float:
    ms = sorted(ms)
    return ms[min(len(ms) - 1, int(round(q * (len(ms) - 1))))]


def wait_up(c: httpx.Client, proc: subprocess.Popen, timeout: float = 60) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise SystemExit(f"station serve exited with {proc.returncode}")
        try:
            if c.get("/api/v1/health").status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise SystemExit("station serve did not answer within 60 s")


def bench_queued(n_requests: int) -> None:
    """``station serve`` (no workers, the tests' quick stages) with three queued jobs."""
    with tempfile.TemporaryDirectory() as d:
        port = free_port()
        env = dict(os.environ, STATION_DATA_DIR=d, STATION_PORT=str(port), STATION_SPAWN_WORKERS="false",
                   STATION_STAGES="tests.station.fakestages:STAGES", PYTHONPATH=str(ROOT))
        env.pop("STATION_HOST", None)
        proc = subprocess.Popen([sys.executable, "-m", "station", "serve"], env=env, cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as c:
                wait_up(c, proc)
                ids = [c.post("/api/v1/captures", json={"sku": f"BENCH-{i}"}).raise_for_status().json()["id"]
                       for i in range(3)]
                listing = c.get("/api/v1/jobs").json()
                assert listing["total"] == 3 and all(j["state"] == "queued" for j in listing["jobs"]), listing
                rows = [("GET /api/v1/jobs", "/api/v1/jobs"), ("GET /api/v1/jobs/{id}", f"/api/v1/jobs/{ids[1]}"),
                        ("GET / (queue page)", "/"), ("GET /jobs/{id} (job page)", f"/jobs/{ids[1]}")]
                for _, url in rows:
                    timed(c, url, 5)                     # warm up
                results = [(name, timed(c, url, n_requests)) for name, url in rows]
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    print(f"station serve on 127.0.0.1 (own process, SQLite, no workers), 3 queued jobs, "
          f"{n_requests} sequential requests each, one keep-alive connection:")
    print(f"  {'request':28s} {'p50 ms':>8s} {'p95 ms':>8s} {'max ms':>8s}")
    for name, ms in results:
        print(f"  {name:28s} {percentile(ms, 0.5):8.2f} {percentile(ms, 0.95):8.2f} {max(ms):8.2f}")
    print()


def fill(store, n: int, folder_root: str) -> None:
    import random

    from station.db import STATES, Job, now

    rng = random.Random(1)
    with store.session() as s, s.begin():
        t = now() - n * 30
        for i in range(n):
            st = rng.choice(STATES)
            s.add(Job(sku=f"SKU-{i:05d}", name=f"product {i}", source="rig", state=st, folder=f"{folder_root}/{i + 1:06d}",
                      timings={"capture": 3.1, "reconstruct": 12.0, "views": 9.8}, archetype="040101",
                      confidence=0.9, created_at=t + 30 * i, updated_at=t + 30 * i + 20,
                      error="turntable: no reply" if st == "failed" else None))


def bench_listing(n_requests: int) -> None:
    import uvicorn

    from station.app import create_app
    from station.config import load_settings

    with tempfile.TemporaryDirectory() as d:
        settings = load_settings(data_dir=Path(d))
        app = create_app(settings)
        fill(app.state.store, 1000, str(settings.jobs_dir))
        port = free_port()
        srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
        th = threading.Thread(target=srv.run, daemon=True)
        th.start()
        while not srv.started:
            time.sleep(0.05)
        base = f"http://127.0.0.1:{port}"
        with httpx.Client(base_url=base, timeout=30) as c:
            assert c.get("/api/v1/jobs?limit=1000").json()["total"] == 1000
            timed(c, "/api/v1/jobs?limit=1000", 3)        # warm up
            print("1,000 jobs in SQLite, uvicorn on 127.0.0.1:")
            print(f"  GET /api/v1/jobs?limit=1000   {summary(timed(c, '/api/v1/jobs?limit=1000', n_requests))}")
            print(f"  GET /api/v1/jobs (100)        {summary(timed(c, '/api/v1/jobs', n_requests))}")
            print(f"  GET /api/v1/jobs?state=failed {summary(timed(c, '/api/v1/jobs?state=failed', n_requests))}")
            print(f"  GET /api/v1/jobs/500          {summary(timed(c, '/api/v1/jobs/500', n_requests))}")
            print(f"  GET / (queue page)            {summary(timed(c, '/', n_requests))}")
        srv.should_exit = True
        th.join(timeout=10)


def bench_while_processing(width: int, height: int) -> None:
    with tempfile.TemporaryDirectory() as d:
        port = free_port()
        env = dict(os.environ, STATION_DATA_DIR=d, STATION_PORT=str(port), STATION_SIM__WIDTH=str(width),
                   STATION_SIM__HEIGHT=str(height), PYOPENGL_PLATFORM="egl", STATION_POLL_S="0.2")
        proc = subprocess.Popen([sys.executable, "-m", "station", "serve"], env=env, cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            base = f"http://127.0.0.1:{port}"
            with httpx.Client(base_url=base, timeout=30) as c:
                t_end = time.monotonic() + 60
                while time.monotonic() < t_end:
                    try:
                        c.get("/api/v1/health")
                        break
                    except httpx.HTTPError:
                        time.sleep(0.2)
                idle = timed(c, "/api/v1/jobs", 30)
                jid = c.post("/api/v1/captures", json={"sku": "BENCH-1"}).json()["id"]
                busy: dict[str, list[float]] = {}
                t0 = time.monotonic()
                state = "queued"
                while state not in ("done", "needs_review", "failed") and time.monotonic() - t0 < 600:
                    t1 = time.perf_counter()
                    state = c.get(f"/api/v1/jobs/{jid}").json()["state"]
                    busy.setdefault(state, []).append((time.perf_counter() - t1) * 1000)
                    busy.setdefault("all", []).extend(timed(c, "/api/v1/jobs", 1))
                    time.sleep(0.1)
                total = time.monotonic() - t0
                job = c.get(f"/api/v1/jobs/{jid}").json()
            print(f"\nstation serve, simulated rig {width}x{height}, whole pipeline: job {state} in {total:.1f} s "
                  f"({', '.join(f'{k} {v:.1f}' for k, v in job['timings_s'].items())} s)")
            print(f"  GET /api/v1/jobs idle              {summary(idle)}")
            print(f"  GET /api/v1/jobs while processing  {summary(busy['all'])}")
            for k, v in busy.items():
                if k != "all":
                    print(f"  GET /api/v1/jobs/{{id}} during {k:15s} {summary(v)}")
        finally:
            proc.terminate()
            proc.wait(timeout=30)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--requests", type=int, default=50)
    ap.add_argument("--no-process", action="store_true", help="Skip the responsiveness run (the whole pipeline).")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--queued-only", action="store_true", help="Only the small queue (three queued jobs).")
    a = ap.parse_args()
    bench_queued(a.requests)
    if a.queued_only:
        return
    bench_listing(a.requests)
    if not a.no_process:
        bench_while_processing(a.width, a.height)


if __name__ == "__main__":
    main()
