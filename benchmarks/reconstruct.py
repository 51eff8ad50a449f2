"""Reconstruction benchmark on the simulated rig: timings and surface errors, medians printed.

    .venv/bin/python benchmarks/reconstruct.py [--rig default|ci] [--n 5] [--seed 0] [--truth-masks] [--mode calibrated|sfm]

For every product (random catalog products from ``--seed``, or the real scans with
``--real``): simulate a capture, run the calibrated reconstruct stage and report
  seconds           the stage (segmentation, calibration check, carving, meshing); "warm" where
                    the capture's empty-rig images were already decoded by an earlier product
                    (as in a running station: every capture of a rig carries the same ones);
  impl mean / p95   reconstruction against the ideal hull (truth masks carved at half the voxel);
  method mean / p95 reconstruction against the truth mesh;
  roof cut          how far the hull's roof over a flat top was cut (0: no top plane found).
``--truth-masks`` carves from the truth masks instead of the segmentation (hull accuracy alone).

``--mode sfm`` withholds the calibration: every camera is simulated off calibration
(``--off-deg`` degrees about a random axis, ``--off-mm`` mm), so rig.json's poses are wrong
and the stage recovers the cameras by structure from motion; it also reports
  sfm s             the structure-from-motion step alone;
  registered        views registered by SfM / views given to it (the rest are placed by angle);
  scale %           scale error of the recovered camera centres against the real ones;
  centre mm         mean / max distance of the recovered camera centres from the real ones.
With ``--truth-masks`` it carves the truth masks with the recovered cameras (SfM accuracy
alone, no segmentation); "ideal" is always the truth masks carved with the real cameras.
Moved cameras make the capture's empty-rig images (background/) stale: in this mode the stage
registers each one to its view by the plate targets' homography before differencing.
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

from pipeline.reconstruct import (ReconstructConfig, carve_hull, clip_roof, load_capture, mesh_hull, read_images,  # noqa: E402
                                  reconstruct, reconstruct_from_masks)
from pipeline.reconstruct.planes import clip_above  # noqa: E402
from pipeline.reconstruct.capture import BACKGROUNDS  # noqa: E402
from pipeline.reconstruct.sfm import recover_views  # noqa: E402


def surface_distance(a: trimesh.Trimesh, b: trimesh.Trimesh, n: int = 30000) -> np.ndarray:
    import igl

    pts, _ = trimesh.sample.sample_surface(a, n, seed=0)
    d2, _, _ = igl.point_mesh_squared_distance(np.asarray(pts, float), np.asarray(b.vertices, float), np.asarray(b.faces, np.int64))
    return np.sqrt(d2)


def real_views(cap_dir: Path) -> list:
    """The capture's views at their real poses (truth.json's off-calibration poses where given)."""
    from dataclasses import replace

    from sim.rig import rotz

    cap = load_capture(cap_dir)
    real = json.loads((cap_dir / "truth" / "truth.json").read_text()).get("real_camera_poses") or {}
    out = []
    for v in cap.views:
        if v.camera in real:
            R0, t0 = np.asarray(real[v.camera]["R"]), np.asarray(real[v.camera]["t"])
            v = replace(v, R=R0 @ rotz(v.turntable_deg), t=t0)
        out.append(v)
    return out


def camera_errors(recovered: list, real: list) -> dict:
    """Scale error (%) and centre distances (mm) of recovered views against the real ones."""
    by = {v.name: v for v in real}
    C = np.array([v.center for v in recovered])
    T = np.array([by[v.name].center for v in recovered])
    scale = np.linalg.norm(C - C.mean(0), axis=1).sum() / np.linalg.norm(T - T.mean(0), axis=1).sum()
    d = np.linalg.norm(C - T, axis=1)
    return {"scale_pct": (scale - 1) * 100, "centre_mean": d.mean(), "centre_max": d.max()}


def run_one(cap_dir: Path, job: Path, truth_masks: bool, mode: str = "calibrated") -> dict:
    cfg = ReconstructConfig(mode=mode)
    exact = ReconstructConfig(tolerated_misses=0)
    cap = load_capture(cap_dir)
    views = real_views(cap_dir)
    tm = [cv2.imread(str(cap_dir / "truth" / "masks" / f"{v.name}.png"), 0) > 0 for v in cap.views]
    sfm = None
    warm = None
    stage_times: dict = {}
    t0 = time.perf_counter()
    top = None
    if truth_masks and mode == "calibrated":
        grid, top = clip_roof(carve_hull(cap.views, tm, cap.plate_diameter, exact), cap.views, read_images(cap.views), exact)
        rec = mesh_hull(grid, exact)
    elif truth_masks:
        images = {v.name: v.read_image() for v in cap.views}
        rv, sfm = recover_views(cap, images, None, cfg.sfm)
        by = {v.name: m for v, m in zip(cap.views, tm)}
        rec, _ = reconstruct_from_masks(rv, [by[v.name] for v in rv], cap.plate_diameter, exact)
    else:
        hits = BACKGROUNDS.hits
        res = reconstruct(cap_dir, job, cfg)
        warm = BACKGROUNDS.hits > hits
        rec = trimesh.load(job / "reconstruct" / "mesh.ply", force="mesh")
        top = res["results"].get("top_plane")
        stage_times = res["timings_s"]
        sfm = res["results"].get("sfm")
        if sfm is not None:
            sfm["seconds"] = res["timings_s"].get("sfm")
    secs = time.perf_counter() - t0
    out: dict = {}
    if sfm is not None:
        from pipeline.reconstruct.sfm import views_from_report

        out = {"sfm_s": sfm.get("seconds") or sum(sfm["timings_s"].values()), "registered": sfm["registered"],
               "sfm_views": sfm["sfm_views"], "placed": sfm["views_placed"], "reproj_px": sfm["reprojection_px"],
               "edge_pct": sfm["targets"]["edge_error_mean_pct"], "corner_rms": sfm["targets"]["corner_rms_mm"],
               **camera_errors(views_from_report(cap, sfm), views)}
    # The ideal hull: truth masks carved from the real camera poses at half the voxel, cut
    # at the same top plane where the reconstruction's roof was cut.
    fine = ReconstructConfig(voxel_mm=cfg.voxel_mm / 2, tolerated_misses=0)
    ideal_grid = carve_hull(views, tm, cap.plate_diameter, fine)
    if top and top["found"]:
        ideal_grid = clip_above(ideal_grid, top["height_mm"])
    ideal = mesh_hull(ideal_grid, fine)
    truth = trimesh.load(cap_dir / "truth" / "mesh.ply", force="mesh")
    di = surface_distance(rec, ideal)
    dm = surface_distance(rec, truth)
    info = json.loads((cap_dir / "truth" / "truth.json").read_text())
    return {"seconds": secs, "impl_mean": di.mean(), "impl_p95": np.percentile(di, 95), "method_mean": dm.mean(),
            "method_p95": np.percentile(dm, 95), "archetype": info.get("archetype"), "views": len(cap.views),
            "backgrounds": {None: "", True: "warm", False: "cold"}[warm],
            "roof_cut_mm": top["clipped_mm"] if top else 0.0, "stage_times": stage_times, **out}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", default="default")
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--real", type=Path, default=None, help="folder with manifest.json of real scans")
    ap.add_argument("--truth-masks", action="store_true")
    ap.add_argument("--mode", default="calibrated", choices=("calibrated", "sfm"))
    ap.add_argument("--off-deg", type=float, default=2.0, help="sfm: every camera's rotation away from rig.json, degrees")
    ap.add_argument("--off-mm", type=float, default=5.0, help="sfm: every camera's shift away from rig.json, mm")
    args = ap.parse_args()
    from sim.capture import simulate_capture
    from sim.degrade import Degradations

    degr = Degradations(off_calibration_deg=args.off_deg, off_calibration_mm=args.off_mm) if args.mode == "sfm" else None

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
            simulate_capture(cap, prod, rig=args.rig, seed=args.seed + i, degradations=degr)
            r = run_one(cap, Path(tmp) / f"job{i}", args.truth_masks, args.mode)
            r["product"] = Path(prod).stem if prod else r["archetype"]
            rows.append(r)
            print(f"{r['product']!s:>24} views {r['views']:3d}  {r['seconds']:6.2f} s {r['backgrounds']:>4}  impl {r['impl_mean']:.3f}/{r['impl_p95']:.3f} mm"
                  f"  method {r['method_mean']:.3f}/{r['method_p95']:.3f} mm  roof cut {r['roof_cut_mm']:.2f} mm", flush=True)
            if "sfm_s" in r:
                print(f"{'':>24} sfm {r['sfm_s']:6.2f} s  registered {r['registered']}/{r['sfm_views']} (placed {r['placed']}/{r['views']})"
                      f"  reproj {r['reproj_px']:.3f} px  targets rms {r['corner_rms']:.3f} mm, edges {r['edge_pct']:+.2f} %"
                      f"  scale {r['scale_pct']:+.3f} %  centres {r['centre_mean']:.2f}/{r['centre_max']:.2f} mm", flush=True)
    fam: dict[str, list] = {}
    for r in rows:
        fam.setdefault(str(r["archetype"])[:2] if r["archetype"] else "scan", []).append(r)
    print(f"\nmedians ({args.mode} mode):")
    for k, rs in sorted(fam.items()):
        print(f"  family {k}: n={len(rs)}  method mean {np.median([r['method_mean'] for r in rs]):.3f} mm"
              f"  p95 {np.median([r['method_p95'] for r in rs]):.3f} mm")
    warm = [r["seconds"] for r in rows if r["backgrounds"] == "warm"]
    if warm:  # the empty-rig images decoded by an earlier job of the same process (a running station)
        print(f"  seconds with the empty-rig images already decoded: {np.median(warm):.2f} (n={len(warm)}); "
              f"decoding them too: {np.median([r['seconds'] for r in rows if r['backgrounds'] == 'cold']):.2f}")
    steps = [k for k in (rows[0]["stage_times"] if rows else {}) if k != "total"]
    warm_rows = [r for r in rows if r["backgrounds"] == "warm"] or rows
    if steps:
        print("  stage steps, median s" + (" (backgrounds decoded)" if warm else "") + ": "
              + ", ".join(f"{k} {np.median([r['stage_times'].get(k, 0.0) for r in warm_rows]):.2f}" for k in steps))
    print(f"  all: seconds {np.median([r['seconds'] for r in rows]):.2f}  impl mean {np.median([r['impl_mean'] for r in rows]):.3f}"
          f"  p95 {np.median([r['impl_p95'] for r in rows]):.3f} mm  method mean {np.median([r['method_mean'] for r in rows]):.3f} mm")
    if args.mode == "sfm":
        print(f"  sfm: seconds {np.median([r['sfm_s'] for r in rows]):.2f}  |scale error| {np.median([abs(r['scale_pct']) for r in rows]):.3f} %"
              f"  centre mean {np.median([r['centre_mean'] for r in rows]):.2f} mm  registered "
              f"{min(r['registered'] for r in rows)}..{max(r['registered'] for r in rows)} of {rows[0]['sfm_views']}")


if __name__ == "__main__":
    main()
