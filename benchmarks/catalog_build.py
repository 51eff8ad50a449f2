"""Median build + export time per archetype (STEP, GLB, OBJ, STL, params.json).

    python benchmarks/catalog_build.py [--sets N] [--seed S]

For each archetype: one warm-up build (the CAD kernel's first use of each surface type costs
extra), then the defaults and N random parameter sets, each built from scratch and exported.
As a baseline in the same run, the same solids are also triangulated by the CAD kernel
(`Shape.tessellate`, the generic route) and written as STL, to compare against the mesh built
from the archetype's own structure. Target: median under 0.5 s per product on 2 cores
(the paper: 5-10 s per modeling script).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import catalog  # noqa: E402


def _time_build(arch, params, out: Path) -> tuple[float, object]:
    t0 = time.perf_counter()
    model = arch.build(params)
    model.export(out)
    return time.perf_counter() - t0, model


def _time_tessellation(model) -> tuple[float, int]:
    import trimesh

    t0 = time.perf_counter()
    verts, tris = model.solid.tessellate(0.2, 0.2)
    tm = trimesh.Trimesh([(v.x, v.y, v.z) for v in verts], tris)
    tm.export(file_type="stl")
    return time.perf_counter() - t0, len(tris)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", type=int, default=5, help="random parameter sets per archetype (besides the defaults)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    t_import = time.perf_counter()
    import cadquery  # noqa: F401

    t_import = time.perf_counter() - t_import
    rows, all_times, all_base = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        for arch in catalog.archetypes():
            _time_build(arch, arch.defaults(), out)  # warm-up
            sets = [arch.defaults()] + [arch.sample(rng) for _ in range(args.sets)]
            times, base, tris, base_tris = [], [], [], []
            for params in sets:
                dt, model = _time_build(arch, params, out)
                times.append(dt)
                tris.append(len(model.mesh.faces))
                bt, bn = _time_tessellation(model)
                base.append(bt)
                base_tris.append(bn)
            rows.append((arch.code, statistics.median(times), max(times), statistics.median(base),
                         int(statistics.median(tris)), int(statistics.median(base_tris)), arch.name))
            all_times += times
            all_base += base
    print(f"cadquery import: {t_import:.2f} s (once per worker)")
    print(f"{'code':<7} {'median s':>9} {'max s':>7} {'tess. s':>8} {'tris':>6} {'tess. tris':>10}  name")
    for code, med, mx, bmed, tri, btri, name in rows:
        print(f"{code:<7} {med:>9.3f} {mx:>7.3f} {bmed:>8.3f} {tri:>6d} {btri:>10d}  {name}")
    med_all = statistics.median(all_times)
    print(f"\nall {len(all_times)} builds: median {med_all:.3f} s, p90 {np.percentile(all_times, 90):.3f} s, "
          f"max {max(all_times):.3f} s (target: median < 0.5 s)")
    print(f"per-archetype medians: median {statistics.median(r[1] for r in rows):.3f} s, "
          f"worst {max(r[1] for r in rows):.3f} s ({max(rows, key=lambda r: r[1])[0]})")
    print(f"baseline (kernel tessellation to STL, same solids): median {statistics.median(all_base):.3f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
