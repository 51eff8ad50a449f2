"""E-stop latency on the simulated rig (emulated trigger box and turntable on ptys, Modbus
lights, the real drivers, rendered cameras) with the station's capture worker watching.

Each run queues a capture and engages the e-stop (the station's flag, as
``POST /api/v1/rig/estop`` sets it) either while the rig collects the images of position 1
(``collecting``: 0.2 s after it fired there) or as the turntable starts its move to
position 1 (``moving``). Printed, median and max over the runs of each kind, in ms from the
e-stop:

- trigger ABORT: the trigger box received its ABORT (no pulse after it is checked);
- last frame: the last image the capture wrote (0 when none came after the e-stop);
- turntable stopped: the turntable received its ABORT (it stops in place, needs homing);
- lights off: the emulated light controller's channels all read 0.

    .venv/bin/python benchmarks/estop.py [--runs 3] [--preset default|ci] [--width W --height H]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def run_one(store, settings, rig, kind: str, sku: str) -> dict:
    from station.jobs import new_capture

    tm, tt, lm = rig.emulated.trigger_model, rig.emulated.turntable_model, rig.emulated.light_model
    pulses: list[float] = []
    es: dict = {}
    fired = threading.Event()

    def on_fire(ch, seq, t):
        pulses.append(time.monotonic())
        fired.set()

    def engage():
        es["wall"], es["mono"] = time.time(), time.monotonic()
        store.set_flag("estop", {"reason": f"benchmark ({kind})", "at": es["wall"]})
        while any(lm.levels()) and time.monotonic() - es["mono"] < 5:
            time.sleep(0.001)
        es["lights_off"] = time.monotonic()

    seq0 = tm.fires
    n_aborts_tm, n_aborts_tt = len(tm.aborts), len(tt.aborts)

    def trigger():
        if kind == "collecting":
            while tm.fires < seq0 + 2:
                time.sleep(0.001)
            time.sleep(0.2)
        else:                         # the move to position 1: after the first fire
            while tm.fires < seq0 + 1:
                time.sleep(0.001)
            while tt.state() != "MOVING":
                time.sleep(0.0005)
        engage()

    tm.add_fire_listener(on_fire)
    th = threading.Thread(target=trigger, daemon=True)
    th.start()
    job = new_capture(store, settings, sku)
    t_end = time.monotonic() + 300
    while store.get(job.id).state not in ("failed", "done", "needs_review") and time.monotonic() < t_end:
        time.sleep(0.02)
    th.join(5)
    tm.remove_fire_listener(on_fire)
    j = store.get(job.id)
    folder = Path(j.folder)
    kept = sorted(folder.glob("capture-failed-*"))
    meta = json.loads((kept[-1] / "capture.json").read_text()) if kept else {}
    frames = [p.stat().st_mtime for p in (kept[-1] / "images").glob("*.png")] if kept else []
    t_tm = tm.aborts[n_aborts_tm] if len(tm.aborts) > n_aborts_tm else None
    t_tt = tt.aborts[n_aborts_tt] if len(tt.aborts) > n_aborts_tt else None
    store.set_flag("estop", None)
    return {
        "kind": kind, "state": j.state, "status": meta.get("status"), "views": len(meta.get("views", [])),
        "trigger_ms": None if t_tm is None else 1000 * (t_tm - es["mono"]),
        "pulses_after_abort": 0 if t_tm is None else sum(1 for t in pulses if t > t_tm),
        "last_frame_ms": 1000 * max(0.0, max(frames, default=0.0) - es["wall"]),
        "turntable_ms": None if t_tt is None else 1000 * (t_tt[0] - es["mono"]),
        "turntable_was_moving": None if t_tt is None else t_tt[2],
        "lights_ms": 1000 * (es["lights_off"] - es["mono"]),
        "error": j.error,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="runs of each kind (collecting, moving)")
    ap.add_argument("--preset", default="default", choices=["default", "ci"])
    ap.add_argument("--width", type=int, default=None)
    ap.add_argument("--height", type=int, default=None)
    ap.add_argument("--verbose", action="store_true", help="print every run")
    args = ap.parse_args()

    import trimesh

    from station.config import load_settings
    from station.db import Store
    from station.rig import backend, close_backend
    from station.stages import Stage, capture_stage
    from station.worker import ESTOP_WATCH_S, Worker

    with tempfile.TemporaryDirectory() as d:
        mesh = Path(d) / "cylinder.ply"
        trimesh.creation.cylinder(radius=40, height=120, sections=48).export(mesh)
        settings = load_settings(None, data_dir=Path(d) / "data", poll_s=0.05, health_s=30.0,
                                 sim={"preset": args.preset, "width": args.width, "height": args.height,
                                      "product": str(mesh), "truth": False, "turntable_deg": [0.0, 120.0, 240.0]})
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        store = Store(settings.db_url)
        stages = [Stage("capture", "capturing", capture_stage)]
        stop = threading.Event()
        w = Worker(settings, store, "capture", stages=stages)
        t = threading.Thread(target=w.run, args=(stop,), daemon=True)
        t.start()
        rig = backend(settings)
        results = []
        try:
            for i in range(args.runs):
                for kind in ("collecting", "moving"):
                    r = run_one(store, settings, rig, kind, f"ESTOP-{i}-{kind}")
                    results.append(r)
                    if args.verbose:
                        print(r)
        finally:
            stop.set()
            t.join(30)
            close_backend()
            store.close()

    cam = rig.rig.cameras[0]
    print(f"e-stop latency, simulated rig '{args.preset}' {cam.width}x{cam.height}, {len(rig.rig.cameras)} cameras "
          f"x 3 positions; worker watch every {ESTOP_WATCH_S * 1000:.0f} ms; {args.runs} runs of each kind")
    bad = [r for r in results if r["state"] != "failed" or r["status"] != "aborted" or r["pulses_after_abort"]]
    for kind in ("collecting", "moving"):
        rs = [r for r in results if r["kind"] == kind]
        print(f"\n  e-stop while {kind} (views kept: {', '.join(str(r['views']) for r in rs)}; turntable moving at "
              f"the stop: {sum(bool(r['turntable_was_moving']) for r in rs)}/{len(rs)})")
        for key, label in (("trigger_ms", "trigger ABORT"), ("last_frame_ms", "last frame"),
                           ("turntable_ms", "turntable stopped"), ("lights_ms", "lights off")):
            vals = [r[key] for r in rs if r[key] is not None]
            if vals:
                print(f"    e-stop -> {label:18s} median {statistics.median(vals):7.1f} ms   max {max(vals):7.1f} ms")
            else:
                print(f"    e-stop -> {label:18s} (not measured)")
    if bad:
        print(f"\n  {len(bad)} run(s) did not end aborted: {bad}")
        raise SystemExit(1)


if __name__ == "__main__":
    main()
