"""Reconstruction benchmark on the simulated rig: timings and surface errors, medians printed.

    .venv/bin/python benchmarks/reconstruct.py [--rig default|ci] [--n 5] [--seed 0] [--truth-masks] [--mode calibrated|sfm]
                                               [--views] [--yaw] [--no-coverage] [--no-limb-fit]

For every product (random catalog products from ``--seed``, or the real scans with
``--real``): simulate a capture, run the calibrated reconstruct stage and report
  seconds           the stage (segmentation, calibration check, carving, meshing); "warm" where
                    the capture's empty-rig images were already decoded by an earlier product
                    (as in a running station: every capture of a rig carries the same ones);
                    "held": the stage run again with the capture's images already decoded, as
                    in a station whose capture hands its frames on (calibrated mode);
  impl mean / p95   reconstruction against the ideal hull: the truth masks rendered at twice the
                    cameras' resolution, carved at half the voxel ("1x": the capture's own
                    truth masks, whose pixel staircase is itself 0.05-0.1 mm off);
  method mean / p95 reconstruction against the truth mesh;
  roof cut          how far the hull's roof over a flat top was cut (0: no top plane found).
``--truth-masks`` carves from the truth masks instead of the segmentation (hull accuracy alone).

``--views`` also runs the views stage on each reconstruction and compares every orthographic
silhouette with the truth mesh's, rendered in the same product frame on the same pixel grid:
  IoU               the lowest over the six views (and front / rear);
  boundary px       the largest over the six views of the median distance from one boundary to
                    the other (both ways).
``--yaw`` captures each product a second time at another yaw (30-150 degrees away, same
parameters and appearance) and reports the IoU of its front, right and top views against the
first capture's (the product frame's yaw comes from the footprint, so they should agree).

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
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.reconstruct import (ReconstructConfig, carve_hull, clip_roof, load_capture, mesh_hull, read_images,  # noqa: E402
                                  reconstruct, reconstruct_from_masks)
from pipeline.reconstruct.planes import clip_above  # noqa: E402
from pipeline.reconstruct.capture import BACKGROUNDS, FRAMES  # noqa: E402
from pipeline.reconstruct.sfm import recover_views, views_from_report  # noqa: E402
from pipeline.views import (SIX_VIEWS, ViewsConfig, boundary_error_px, make_views, render_ortho, shift_to_grid,  # noqa: E402
                            silhouette_iou)
from sim.capture import fine_truth_masks, simulate_capture  # noqa: E402
from sim.degrade import Degradations  # noqa: E402
from sim.rig import rotz  # noqa: E402


def surface_distance(a: trimesh.Trimesh, b: trimesh.Trimesh, n: int = 30000) -> np.ndarray:
    import igl

    pts, _ = trimesh.sample.sample_surface(a, n, seed=0)
    d2, _, _ = igl.point_mesh_squared_distance(np.asarray(pts, float), np.asarray(b.vertices, float), np.asarray(b.faces, np.int64))
    return np.sqrt(d2)


def real_views(cap_dir: Path) -> list:
    """The capture's views at their real poses (truth.json's off-calibration poses where given)."""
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
    C = np.array([v.centre for v in recovered])
    T = np.array([by[v.name].centre for v in recovered])
    scale = np.linalg.norm(C - C.mean(0), axis=1).sum() / np.linalg.norm(T - T.mean(0), axis=1).sum()
    d = np.linalg.norm(C - T, axis=1)
    return {"scale_pct": (scale - 1) * 100, "centre_mean": d.mean(), "centre_max": d.max()}


def view_errors(job: Path, cap_dir: Path) -> dict:
    """Run the views stage on ``job`` and compare its six silhouettes with the truth mesh's."""
    make_views(job, ViewsConfig(color=False), capture_dir=cap_dir)
    doc = json.loads((job / "views" / "views.json").read_text())
    pose = np.asarray(doc["pose_in_rig"])
    truth = trimesh.load(cap_dir / "truth" / "mesh.ply", force="mesh")
    truth.apply_transform(np.linalg.inv(pose))
    out = {}
    for name in SIX_VIEWS:
        e = doc["views"][name]
        sil = cv2.imread(str(job / "views" / e["silhouette"]), 0) > 0
        ref = render_ortho(truth, name, e["mm_per_px"], origin_mm=np.asarray(e["origin_mm"]), size=sil.shape).silhouette
        out[name] = {"iou": silhouette_iou(sil, ref),
                     "boundary_px": max(boundary_error_px(sil, ref), boundary_error_px(ref, sil))}
    return out


def yaw_agreement(job_a: Path, job_b: Path) -> dict:
    """IoU of the front, right and top silhouettes of two jobs of the same product."""
    da = json.loads((job_a / "views" / "views.json").read_text())
    db = json.loads((job_b / "views" / "views.json").read_text())
    out = {}
    for name in ("front", "right", "top"):
        ea, eb = da["views"][name], db["views"][name]
        a = cv2.imread(str(job_a / "views" / ea["silhouette"]), 0) > 0
        b = cv2.imread(str(job_b / "views" / eb["silhouette"]), 0) > 0
        out[name] = silhouette_iou(a, shift_to_grid(b, eb, ea, a.shape))
    return out


FINE_SCALE = 2  # the ideal hull's truth masks, times the cameras' resolution


def run_one(cap_dir: Path, job: Path, truth_masks: bool, mode: str = "calibrated",
            fine_masks: dict | None = None, coverage: bool = True, clip_silhouettes: bool = False,
            limb_fit: bool = True) -> dict:
    cfg = ReconstructConfig(mode=mode, clip_silhouettes=clip_silhouettes)
    cfg.segment.coverage = coverage
    cfg.segment.limb_fit = limb_fit
    exact = ReconstructConfig(tolerated_misses=0)
    cap = load_capture(cap_dir)
    views = real_views(cap_dir)
    tm = [cv2.imread(str(cap_dir / "truth" / "masks" / f"{v.name}.png"), 0) > 0 for v in cap.views]
    sfm = None
    warm = None
    stage_times: dict = {}
    held_s, held_times = None, {}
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
        FRAMES.clear()  # the images decoded from the capture folder (`station process`)
        res = reconstruct(cap_dir, job, cfg)
        warm = BACKGROUNDS.hits > hits
        if mode == "calibrated":
            # Again with the frames already decoded, as in a station whose capture hands them
            # on (`drivers.Rig.capture(on_frame=)`): the same state as after the first run's reads.
            t1 = time.perf_counter()
            held = reconstruct(cap_dir, job.with_name(job.name + "_held"), cfg)
            held_s = time.perf_counter() - t1
            held_times = held["timings_s"]
            shutil.rmtree(job.with_name(job.name + "_held"))
            t0 += held_s  # not counted in the first run's seconds
        rec = trimesh.load(job / "reconstruct" / "mesh.ply", force="mesh")
        top = res["results"].get("top_plane")
        stage_times = res["timings_s"]
        sfm = res["results"].get("sfm")
        if sfm is not None:
            sfm["seconds"] = res["timings_s"].get("sfm")
    secs = time.perf_counter() - t0
    out: dict = {}
    if sfm is not None:
        out = {"sfm_s": sfm.get("seconds") or sum(sfm["timings_s"].values()), "registered": sfm["registered"],
               "sfm_views": sfm["sfm_views"], "placed": sfm["views_placed"], "reproj_px": sfm["reprojection_px"],
               "edge_pct": sfm["targets"]["edge_error_mean_pct"], "corner_rms": sfm["targets"]["corner_rms_mm"],
               **camera_errors(views_from_report(cap, sfm), views)}
    # The ideal hull: the truth masks at twice the cameras' resolution carved from the real
    # camera poses at half the voxel, cut at the same top plane where the reconstruction's
    # roof was cut. (The full-resolution truth masks carved so, "ideal 1x", are printed too:
    # their pixel staircase puts that hull 0.05-0.1 mm off the fine one.)
    fine = ReconstructConfig(voxel_mm=cfg.voxel_mm / 2, tolerated_misses=0)

    def ideal_hull(vs: list, ms: list) -> trimesh.Trimesh:
        g = carve_hull(vs, ms, cap.plate_diameter, fine)
        if top and top["found"]:
            g = clip_above(g, top["height_mm"])
        return mesh_hull(g, fine)

    ideal1 = ideal_hull(views, tm)
    ideal = ideal1 if fine_masks is None else ideal_hull([v.scaled(FINE_SCALE) for v in views], [fine_masks[v.name] for v in views])
    truth = trimesh.load(cap_dir / "truth" / "mesh.ply", force="mesh")
    di = surface_distance(rec, ideal)
    d1 = surface_distance(rec, ideal1)
    dm = surface_distance(rec, truth)
    info = json.loads((cap_dir / "truth" / "truth.json").read_text())
    return {"seconds": secs, "impl_mean": di.mean(), "impl_p95": np.percentile(di, 95),
            "impl1_mean": d1.mean(), "impl1_p95": np.percentile(d1, 95), "method_mean": dm.mean(),
            "method_p95": np.percentile(dm, 95), "archetype": info.get("archetype"), "views": len(cap.views),
            "backgrounds": {None: "", True: "warm", False: "cold"}[warm],
            "roof_cut_mm": top["clipped_mm"] if top else 0.0, "stage_times": stage_times,
            "held_s": held_s, "held_times": held_times, **out}


def _parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", default="default")
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--real", type=Path, default=None, help="folder with manifest.json of real scans")
    ap.add_argument("--truth-masks", action="store_true")
    ap.add_argument("--mode", default="calibrated", choices=("calibrated", "sfm"))
    ap.add_argument("--off-deg", type=float, default=2.0, help="sfm: every camera's rotation away from rig.json, degrees")
    ap.add_argument("--off-mm", type=float, default=5.0, help="sfm: every camera's shift away from rig.json, mm")
    ap.add_argument("--clip-silhouettes", action="store_true", help="cut roofs the images show no plane for where the "
                    "silhouettes allow (ReconstructConfig.clip_silhouettes)")
    ap.add_argument("--no-coverage", action="store_true", help="carve the binary masks alone (segment.coverage off): the baseline")
    ap.add_argument("--no-limb-fit", action="store_true", help="leave out the limb fit of the boundary (segment.limb_fit off)")
    ap.add_argument("--views", action="store_true", help="also compare the orthographic views with the truth mesh's")
    ap.add_argument("--yaw", action="store_true", help="also capture each product again at another yaw and compare the views")
    args = ap.parse_args()
    if (args.views or args.yaw) and args.truth_masks:
        ap.error("--views and --yaw run the views stage on the stage's reconstruction: leave out --truth-masks")
    return args


def _products(args: argparse.Namespace) -> list:
    """The products to capture: the real scans' files (``--real``), or None (random) each."""
    if args.real is not None:
        man = json.loads((args.real / "manifest.json").read_text())
        return [str(args.real / it["file"]) for it in man["items"]][: args.n]
    return [None] * args.n


def _yaw_check(r: dict, i: int, prod: str | None, cap: Path, tmp: str, args: argparse.Namespace,
               degr: Degradations | None) -> None:
    """Capture product ``i`` again at another yaw and put the views' agreement into ``r``."""
    info = json.loads((cap / "truth" / "truth.json").read_text())
    yaw0 = float(np.degrees(np.arctan2(info["pose"][1][0], info["pose"][0][0])))
    delta = float(np.random.default_rng(args.seed + i).uniform(30.0, 150.0))
    capb, jobb = Path(tmp) / f"cap{i}_yaw", Path(tmp) / f"job{i}_yaw"
    simulate_capture(capb, prod if prod else info["archetype"], rig=args.rig, seed=args.seed + i,
                     params=None if prod else info["parameters"], yaw_deg=yaw0 + delta, degradations=degr,
                     depth=False)
    cfg_b = ReconstructConfig(mode=args.mode)
    cfg_b.segment.coverage = not args.no_coverage
    cfg_b.segment.limb_fit = not args.no_limb_fit
    reconstruct(capb, jobb, cfg_b)
    make_views(jobb, ViewsConfig(color=False), capture_dir=capb)
    r["yaw_iou"] = yaw_agreement(Path(tmp) / f"job{i}", jobb)
    r["yaw_delta"] = delta
    print(f"{'':>24} yaw +{delta:.0f} deg: front {r['yaw_iou']['front']:.4f}  right {r['yaw_iou']['right']:.4f}"
          f"  top {r['yaw_iou']['top']:.4f}", flush=True)


def _product_row(i: int, prod: str | None, tmp: str, args: argparse.Namespace, degr: Degradations | None) -> dict:
    """Capture product ``i``, reconstruct it, print its lines; its row (the capture and job removed)."""
    cap = Path(tmp) / f"cap{i}"
    simulate_capture(cap, prod, rig=args.rig, seed=args.seed + i, degradations=degr, depth=False)
    fm = fine_truth_masks(prod, args.rig, args.seed + i, FINE_SCALE, degradations=degr)
    r = run_one(cap, Path(tmp) / f"job{i}", args.truth_masks, args.mode, fm, not args.no_coverage,
                args.clip_silhouettes, not args.no_limb_fit)
    del fm
    r["product"] = Path(prod).stem if prod else r["archetype"]
    held = f" ({r['held_s']:.2f} held)" if r["held_s"] is not None else ""
    print(f"{r['product']!s:>24} views {r['views']:3d}  {r['seconds']:6.2f} s {r['backgrounds']:>4}{held}  impl {r['impl_mean']:.3f}/{r['impl_p95']:.3f} mm"
          f" (1x {r['impl1_mean']:.3f}/{r['impl1_p95']:.3f})"
          f"  method {r['method_mean']:.3f}/{r['method_p95']:.3f} mm  roof cut {r['roof_cut_mm']:.2f} mm", flush=True)
    if args.views or args.yaw:
        r["views_err"] = view_errors(Path(tmp) / f"job{i}", cap)
        ve = r["views_err"]
        print(f"{'':>24} views: IoU min {min(x['iou'] for x in ve.values()):.4f} (front {ve['front']['iou']:.4f},"
              f" right {ve['right']['iou']:.4f}, top {ve['top']['iou']:.4f})"
              f"  boundary px max {max(x['boundary_px'] for x in ve.values()):.2f}", flush=True)
    if args.yaw:
        _yaw_check(r, i, prod, cap, tmp, args, degr)
    for d in (cap, Path(tmp) / f"job{i}", Path(tmp) / f"cap{i}_yaw", Path(tmp) / f"job{i}_yaw"):
        shutil.rmtree(d, ignore_errors=True)  # a capture is a few hundred MB
    if "sfm_s" in r:
        print(f"{'':>24} sfm {r['sfm_s']:6.2f} s  registered {r['registered']}/{r['sfm_views']} (placed {r['placed']}/{r['views']})"
              f"  reproj {r['reproj_px']:.3f} px  targets rms {r['corner_rms']:.3f} mm, edges {r['edge_pct']:+.2f} %"
              f"  scale {r['scale_pct']:+.3f} %  centres {r['centre_mean']:.2f}/{r['centre_max']:.2f} mm", flush=True)
    return r


def _print_timings(rows: list[dict]) -> None:
    """The medians of the stage's seconds: warm and cold backgrounds, held frames, per step."""
    warm = [r["seconds"] for r in rows if r["backgrounds"] == "warm"]
    if warm:  # the empty-rig images decoded by an earlier job of the same process (a running station)
        print(f"  seconds with the empty-rig images already decoded: {np.median(warm):.2f} (n={len(warm)}); "
              f"decoding them too: {np.median([r['seconds'] for r in rows if r['backgrounds'] == 'cold']):.2f}")
    held = [r["held_s"] for r in rows if r["held_s"] is not None]
    if held:  # every product's second run: its empty-rig images were decoded by its first
        print(f"  seconds with the empty-rig images decoded and the frames handed on by the capture (held): "
              f"{np.median(held):.2f} (n={len(held)}), steps: " + ", ".join(
                  f"{k} {np.median([r['held_times'].get(k, 0.0) for r in rows if r['held_times']]):.2f}"
                  for k in rows[0]["held_times"] if k != "total"))
    steps = [k for k in (rows[0]["stage_times"] if rows else {}) if k != "total"]
    warm_rows = [r for r in rows if r["backgrounds"] == "warm"] or rows
    if steps:
        print("  stage steps, median s" + (" (backgrounds decoded)" if warm else "") + ": "
              + ", ".join(f"{k} {np.median([r['stage_times'].get(k, 0.0) for r in warm_rows]):.2f}" for k in steps))


def _print_views(rows: list[dict]) -> None:
    """The medians and extremes of the views' IoU and boundary error, over all and per view."""
    ious = np.array([[r["views_err"][n]["iou"] for n in SIX_VIEWS] for r in rows])
    bpx = np.array([[r["views_err"][n]["boundary_px"] for n in SIX_VIEWS] for r in rows])
    print(f"  views: IoU median {np.median(ious):.4f}, lowest {ious.min():.4f}; products with every view over 0.99:"
          f" {int((ious.min(1) > 0.99).sum())}/{len(rows)}; median boundary error (px) median {np.median(bpx):.2f},"
          f" largest {bpx.max():.2f}")
    for j, n in enumerate(SIX_VIEWS):
        print(f"    {n:>6}: IoU median {np.median(ious[:, j]):.4f}, lowest {ious[:, j].min():.4f};"
              f" boundary px median {np.median(bpx[:, j]):.2f}, largest {bpx[:, j].max():.2f}")


def _print_medians(rows: list[dict], args: argparse.Namespace) -> None:
    fam: dict[str, list] = {}
    for r in rows:
        fam.setdefault(str(r["archetype"])[:2] if r["archetype"] else "scan", []).append(r)
    print(f"\nmedians ({args.mode} mode):")
    for k, rs in sorted(fam.items()):
        print(f"  family {k}: n={len(rs)}  method mean {np.median([r['method_mean'] for r in rs]):.3f} mm"
              f"  p95 {np.median([r['method_p95'] for r in rs]):.3f} mm")
    _print_timings(rows)
    print(f"  all: seconds {np.median([r['seconds'] for r in rows]):.2f}  impl mean {np.median([r['impl_mean'] for r in rows]):.3f}"
          f"  p95 {np.median([r['impl_p95'] for r in rows]):.3f} mm (ideal 1x: {np.median([r['impl1_mean'] for r in rows]):.3f}"
          f" / {np.median([r['impl1_p95'] for r in rows]):.3f})  method mean {np.median([r['method_mean'] for r in rows]):.3f} mm")
    if args.views or args.yaw:
        _print_views(rows)
    if args.yaw:
        yi = np.array([[r["yaw_iou"][n] for n in ("front", "right", "top")] for r in rows])
        print(f"  yaw: front-view IoU median {np.median(yi[:, 0]):.4f}, lowest {yi[:, 0].min():.4f}; all three views over"
              f" 0.98 for {int((yi.min(1) > 0.98).sum())}/{len(rows)} products")
    if args.mode == "sfm":
        print(f"  sfm: seconds {np.median([r['sfm_s'] for r in rows]):.2f}  |scale error| {np.median([abs(r['scale_pct']) for r in rows]):.3f} %"
              f"  centre mean {np.median([r['centre_mean'] for r in rows]):.2f} mm  registered "
              f"{min(r['registered'] for r in rows)}..{max(r['registered'] for r in rows)} of {rows[0]['sfm_views']}")


def main() -> None:
    args = _parse_args()
    degr = Degradations(off_calibration_deg=args.off_deg, off_calibration_mm=args.off_mm) if args.mode == "sfm" else None
    with tempfile.TemporaryDirectory() as tmp:
        rows = [_product_row(i, prod, tmp, args, degr) for i, prod in enumerate(_products(args))]
    _print_medians(rows, args)


if __name__ == "__main__":
    main()
