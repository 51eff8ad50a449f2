"""Seconds per simulated capture: the default rig (1280x960, 25 cameras x 3 turntable
positions = 75 views) and the CI rig (640x480, 25 views), truth included.

    PYOPENGL_PLATFORM=egl .venv/bin/python benchmarks/sim_capture.py [--repeat N] [--product CODE|FILE]

Prints the median over N captures (after one warm-up capture per rig that also creates the
renderer), with and without depth maps, the CPU seconds (all threads) per capture, which
depend less on what else the machine runs, and the median render time per view.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _cpu() -> float:
    """CPU seconds of this process, all threads (the renderer's included)."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--product", default=None, help="archetype code or mesh file (default: a catalog box, else a box mesh)")
    args = ap.parse_args()

    import trimesh

    from sim.capture import simulate_capture
    from sim.products import from_trimesh
    from sim.render import build_scene
    from sim.rig import rig_preset

    product = args.product
    if product is None:
        try:
            import catalog

            product = next(a.code for a in catalog.archetypes() if a.family == "02")
        except Exception:
            product = from_trimesh(trimesh.creation.box((60.0, 160.0, 210.0)), "box")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("ci", "default"):
            rig = rig_preset(name)
            n_views = len(rig.views())
            simulate_capture(Path(tmp) / "warm", product, rig, seed=0)
            for depth in (True, False):
                times, cpu = [], []
                for k in range(args.repeat):
                    c0, t0 = _cpu(), time.perf_counter()
                    simulate_capture(Path(tmp) / f"{name}{k}", product, rig, seed=k, depth=depth)
                    times.append(time.perf_counter() - t0)
                    cpu.append(_cpu() - c0)
                rows.append((name, n_views, depth, statistics.median(times), min(times), statistics.median(cpu)))
            from sim.capture import resolve_product

            scene = build_scene(resolve_product(product, 0), rig, seed=0)
            per_view = []
            for v in rig.views()[: min(n_views, 25)]:
                t0 = time.perf_counter()
                scene.render_clean(v.camera, v.turntable_deg)
                per_view.append(time.perf_counter() - t0)
            rows[-1] = rows[-1] + (statistics.median(per_view),)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{os.cpu_count()} CPUs, load average {load:.1f} at the end")
    print(f"{'rig':8} {'views':>5} {'depth':>5} {'median s':>9} {'min s':>7} {'CPU s':>7}")
    for r in rows:
        print(f"{r[0]:8} {r[1]:5d} {str(r[2]):>5} {r[3]:9.2f} {r[4]:7.2f} {r[5]:7.2f}"
              + (f"   render per view (median): {r[6]:.3f} s" if len(r) > 6 else ""))


if __name__ == "__main__":
    main()
