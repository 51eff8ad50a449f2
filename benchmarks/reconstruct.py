"""Reconstruction benchmark on the simulated rig: timings and surface errors, medians printed.

    .venv/bin/python benchmarks/reconstruct.py [--rig default|ci] [--n 5] [--seed 0] [--truth-masks]

For every product (random catalog products from ``--seed``, or the real scans with
``--real``): simulate a capture, run the calibrated reconstruct stage and report
  seconds           the stage (segmentation, calibration check, carving, meshing);
  impl mean / p95   reconstruction against the ideal hull (truth masks carved at half the voxel);
  method mean / p95 reconstruction against the truth mesh.
``--truth-masks`` carves from the truth masks instead of the segmentation (hull accuracy alone).
SfM mode is not built yet and is not timed.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.reconstruct import ReconstructConfig, load_capture, reconstruct, reconstruct_from_masks  # noqa: E402


def surface_distance(a: trimesh.Trimesh, b: trimesh.Trimesh, n: int = 30000) -> np.ndarray:
    import igl

    pts, _ = trimesh.sample.sample_surface(a, n, seed=0)
    d2, _, _ = igl.point_mesh_squared_distance(np.asarray(pts, float), np.asarray(b.vertices, float), np.asarray(b.faces, np.int64))
    return np.sqrt(d2)


def run_one(cap_dir: Path, job: Path, truth_masks: bool) -> dict:
    cfg = ReconstructConfig()
    exact = ReconstructConfig(tolerated_misses=0)
    cap = load_capture(cap_dir)
    tm = [cv2.imread(str(cap_dir / "truth" / "masks" / f"{v.name}.png"), 0) > 0 for v in cap.views]
    t0 = time.perf_counter()
    if truth_masks:
        rec, _ = reconstruct_from_masks(cap.views, tm, cap.plate_diameter, exact)
    else:
        reconstruct(cap_dir, job, cfg)
        rec = trimesh.load(job / "reconstruct" / "mesh.ply", force="mesh")
    secs = time.perf_counter() - t0
    ideal, _ = reconstruct_from_masks(cap.views, tm, cap.plate_diameter, ReconstructConfig(voxel_mm=cfg.voxel_mm / 2, tolerated_misses=0))
    truth = trimesh.load(cap_dir / "truth" / "mesh.ply", force="mesh")
    di = surface_distance(rec, ideal)
    dm = surface_distance(rec, truth)
    info = json.loads((cap_dir / "truth" / "truth.json").read_text())
    return {"seconds": secs, "impl_mean": di.mean(), "impl_p95": np.percentile(di, 95), "method_mean": dm.mean(),
            "method_p95": np.percentile(dm, 95), "archetype": info.get("archetype"), "views": len(cap.views)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", default="default")
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--real", type=Path, default=None, help="folder with manifest.json of real scans")
    ap.add_argument("--truth-masks", action="store_true")
    args = ap.parse_args()
    from sim.capture import simulate_capture

    products: list = []
    if args.real is not None:
        man = json.loads((args.real / "manifest.json").read_text())
        products = [str(args.real / it["file"]) for it in man["items"]][: args.n]
    else:
        products = [None] * args.n
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, prod in enumerate(products):
            cap = Path(tmp) / f"cap{i}"
            simulate_capture(cap, prod, rig=args.rig, seed=args.seed + i)
            r = run_one(cap, Path(tmp) / f"job{i}", args.truth_masks)
            r["product"] = Path(prod).stem if prod else r["archetype"]
            rows.append(r)
            print(f"{r['product']!s:>24} views {r['views']:3d}  {r['seconds']:6.2f} s  impl {r['impl_mean']:.3f}/{r['impl_p95']:.3f} mm"
                  f"  method {r['method_mean']:.3f}/{r['method_p95']:.3f} mm", flush=True)
    fam: dict[str, list] = {}
    for r in rows:
        fam.setdefault(str(r["archetype"])[:2] if r["archetype"] else "scan", []).append(r)
    print("\nmedians (calibrated mode):")
    for k, rs in sorted(fam.items()):
        print(f"  family {k}: n={len(rs)}  method mean {np.median([r['method_mean'] for r in rs]):.3f} mm"
              f"  p95 {np.median([r['method_p95'] for r in rs]):.3f} mm")
    print(f"  all: seconds {np.median([r['seconds'] for r in rows]):.2f}  impl mean {np.median([r['impl_mean'] for r in rows]):.3f}"
          f"  p95 {np.median([r['impl_p95'] for r in rows]):.3f} mm")


if __name__ == "__main__":
    main()
