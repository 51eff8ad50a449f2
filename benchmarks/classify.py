"""Classifier cascade benchmark: latency per product and the real scans through the simulated rig.

    .venv/bin/python benchmarks/classify.py [--products 20] [--real validation/real-scans]
                                            [--work /tmp/classify-bench] [--rig default --rig ci] [--json out.json]

Latency: the whole cascade (silhouette PNGs of the views stage at 0.2 mm/px read from disk,
standardisation, PCA symmetry measures, the ONNX network, the decision) on catalog products
at random parameters; prints the median and the 90th percentile.
Real scans: every mesh in ``manifest.json`` is captured by the simulated rig, reconstructed
and turned into views (cached under --work), then classified; prints the catalogable
decision and the macro family against the manifest, for every --rig given (the station's
`default` rig, reconstructed at 1 mm voxels, and the reduced `ci` preset at 2 mm, by default).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.classify import Cascade, ClassifyConfig, classify_silhouettes, read_silhouettes, views_scale  # noqa: E402
from pipeline.classify.section import MM_PER_PX  # noqa: E402


MODELS: dict = {}  # ClassifyConfig overrides (--models)
RIG_VOXEL_MM = {"default": 1.0, "ci": 2.0}  # the station's reconstruction voxel on its rig; coarser on the ci preset


def latency(n: int, seed: int, work: Path) -> dict:
    import catalog
    from pipeline.views import VIEW_AXES, render_ortho

    rng = np.random.default_rng(seed)
    cas = Cascade.load(Path(MODELS["models_dir"])) if MODELS else Cascade.load()
    arts = catalog.archetypes()
    times = []
    for i in range(n):
        a = arts[int(rng.integers(len(arts)))]
        mesh = a.build(a.sample(rng)).mesh
        d = work / "latency" / f"p{i}"
        d.mkdir(parents=True, exist_ok=True)
        for v in ("front", "right", "top", "bottom"):
            cv2.imwrite(str(d / f"silhouette_{v}.png"), render_ortho(mesh, v, 0.2, 2.0).silhouette.astype(np.uint8) * 255)
        t0, c0 = time.perf_counter(), time.process_time()
        cas.classify(read_silhouettes(d))
        times.append((time.perf_counter() - t0, time.process_time() - c0))
    ms = np.array(times[1:] if len(times) > 1 else times) * 1000
    return {"products": n, "median_ms": round(float(np.median(ms[:, 0])), 2),
            "p90_ms": round(float(np.percentile(ms[:, 0], 90)), 2), "cpu_median_ms": round(float(np.median(ms[:, 1])), 2)}


def real_scans_direct(root: Path) -> dict:
    """The real-scan meshes rendered directly (a perfect reconstruction), no rig."""
    import trimesh

    from training import dataset

    man = json.loads((root / "manifest.json").read_text())
    rows = []
    for it in man["items"]:
        mesh = trimesh.load(root / it["file"], force="mesh")
        r = classify_silhouettes(dataset.render_silhouettes(mesh, mm_per_px=MM_PER_PX), ClassifyConfig(**MODELS),
                                 MM_PER_PX)
        fam = r.archetype[:2] if r.archetype else None
        rows.append({"file": it["file"], "archetype": r.archetype, "catalogable": r.catalogable,
                     "rotational": r.rotational, "confidence": r.confidence,
                     "catalogable_right": r.catalogable == it["catalogable"],
                     "family_right": (fam in it["family"]) if it["catalogable"] else None,
                     "expected_catalogable": it["catalogable"], "expected_family": it["family"]})
    cat = [r for r in rows if r["expected_catalogable"]]
    return {"rows": rows, "catalogable_right": sum(r["catalogable_right"] for r in rows), "products": len(rows),
            "family_right": sum(bool(r["family_right"]) for r in cat), "catalogable_products": len(cat)}


def real_scans(root: Path, work: Path, rig: str, voxel_mm: float = 2.0, mm_per_px: float = 0.5,
               cached_only: bool = False) -> dict:
    """Each scan captured by the simulated rig, reconstructed and projected (coarse voxels and views:
    the classifier is scale-free), then classified."""
    from pipeline.reconstruct import ReconstructConfig, reconstruct
    from pipeline.views import ViewsConfig, make_views
    from sim.capture import simulate_capture

    man = json.loads((root / "manifest.json").read_text())
    rows = []
    for i, it in enumerate(man["items"]):
        name = it["file"].rsplit(".", 1)[0]
        job = work / "real" / rig / name
        if not (job / "views" / "views.json").is_file():
            if cached_only:
                continue
            t0 = time.time()
            simulate_capture(job / "capture", root / it["file"], rig=rig, seed=1000 + i, depth=False)
            reconstruct(job / "capture", job, ReconstructConfig(voxel_mm=voxel_mm))
            make_views(job, ViewsConfig(color=False, mm_per_px=mm_per_px))
            print(f"  {name}: captured, reconstructed and projected in {time.time() - t0:.0f} s", flush=True)
        r = classify_silhouettes(read_silhouettes(job / "views"), ClassifyConfig(**MODELS),
                                 views_scale(job / "views", "top"))
        fam = r.archetype[:2] if r.archetype else None
        rows.append({"file": it["file"], "expected_catalogable": it["catalogable"], "expected_family": it["family"],
                     "expected_rotational": it["rotational"], "catalogable": r.catalogable, "archetype": r.archetype,
                     "rotational": r.rotational, "confidence": r.confidence, "needs_review": r.needs_review,
                     "candidates": [c["archetype"] for c in r.candidates],
                     "catalogable_right": r.catalogable == it["catalogable"],
                     "family_right": (fam in it["family"]) if it["catalogable"] else None})
    cat = [r for r in rows if r["expected_catalogable"]]
    return {"rig": rig, "rows": rows,
            "catalogable_right": sum(r["catalogable_right"] for r in rows), "products": len(rows),
            "family_right": sum(bool(r["family_right"]) for r in cat), "catalogable_products": len(cat),
            "rotational_right": sum(r["rotational"] == r["expected_rotational"] for r in rows)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--products", type=int, default=20)
    ap.add_argument("--seed", type=int, default=99)
    ap.add_argument("--real", type=Path, default=Path(__file__).resolve().parents[1] / "validation" / "real-scans")
    ap.add_argument("--rig", action="append", choices=tuple(RIG_VOXEL_MM),
                    help="simulated rig preset for the real scans; repeat for several (default: default and ci)")
    ap.add_argument("--voxel", type=float, default=None,
                    help=f"reconstruction voxel for the real scans, mm (default per rig: {RIG_VOXEL_MM})")
    ap.add_argument("--work", type=Path, default=Path("/tmp/classify-bench"))
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--cached-only", action="store_true", help="only the scans whose views are already under --work")
    ap.add_argument("--direct-only", action="store_true", help="real scans only rendered directly, not through the rig")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--models", type=Path, help="classifier models folder (default: the shipped models)")
    ap.add_argument("--docs", type=Path, help="write DOCS/classifier/benchmark.md")
    a = ap.parse_args()
    if a.models:
        MODELS["models_dir"] = str(a.models)
    out = {"latency": latency(a.products, a.seed, a.work)}
    print(f"cascade latency: median {out['latency']['median_ms']} ms, p90 {out['latency']['p90_ms']} ms "
          f"per product, CPU time median {out['latency']['cpu_median_ms']} ms ({a.products} products, "
          f"0.2 mm/px silhouettes from disk)")
    if not a.no_real and (a.real / "manifest.json").is_file():
        d = real_scans_direct(a.real)
        out["real_scans_direct"] = d
        print(f"real scans, meshes rendered directly: catalogable right {d['catalogable_right']}/{d['products']}, "
              f"macro family right {d['family_right']}/{d['catalogable_products']}")
        for r in d["rows"]:
            print(f"  {r['file']:28s} expected {'cat' if r['expected_catalogable'] else 'not':3s} "
                  f"{','.join(r['expected_family']) or '-':6s} got {r['archetype'] or 'not catalogable':16s} "
                  f"rot {r['rotational']!s:5s} conf {r['confidence']}")
        if a.direct_only:
            if a.json:
                a.json.write_text(json.dumps(out, indent=1))
            if a.docs:
                write_markdown(out, a.docs / "classifier" / "benchmark.md")
            return
        for rig in a.rig or ("default", "ci"):
            rs = real_scans(a.real, a.work, rig, a.voxel or RIG_VOXEL_MM[rig], cached_only=a.cached_only)
            out[f"real_scans_{rig}"] = rs
            print(f"real scans ({rs['rig']} rig): catalogable right {rs['catalogable_right']}/{rs['products']}, "
                  f"macro family right {rs['family_right']}/{rs['catalogable_products']}, "
                  f"rotational right {rs['rotational_right']}/{rs['products']}")
            for r in rs["rows"]:
                print(f"  {r['file']:28s} expected {'cat' if r['expected_catalogable'] else 'not':3s} "
                      f"{','.join(r['expected_family']) or '-':6s} got {r['archetype'] or 'not catalogable':16s} "
                      f"rot {r['rotational']!s:5s} conf {r['confidence']} review {r['needs_review']}")
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
    if a.docs:
        write_markdown(out, a.docs / "classifier" / "benchmark.md")


def write_markdown(out: dict, path: Path) -> None:
    import os

    lat = out["latency"]
    lines = ["# Classifier benchmark", "", "Written by `benchmarks/classify.py`.", "",
             f"Whole cascade per product (silhouette PNGs at 0.2 mm/px read from disk, standardisation, symmetry "
             f"measures, ONNX network, decision): median {lat['median_ms']} ms, 90th percentile {lat['p90_ms']} ms, "
             f"median CPU time {lat['cpu_median_ms']} ms "
             f"over {lat['products']} products (load average {os.getloadavg()[0]:.1f} on this machine's cores "
             f"while measuring).", ""]
    rigs = [(k, f"Real scans through the simulated rig ({out[k]['rig']})") for k in out if k.startswith("real_scans_")
            and k != "real_scans_direct"]
    for key, title in (*rigs, ("real_scans_direct", "Real scans rendered directly (a perfect reconstruction)")):
        if key not in out:
            continue
        rs = out[key]
        lines += [f"## {title}", "",
                  (f"Rig preset `{rs['rig']}`. " if "rig" in rs else "")
                  + f"Catalogable decision right for {rs['catalogable_right']}/{rs['products']}; macro family right "
                  f"for {rs['family_right']}/{rs['catalogable_products']} catalogable products.", "",
                  "| scan | expected | result | rotational | confidence |", "| --- | --- | --- | --- | --- |"]
        for r in rs["rows"]:
            exp = ("catalogable " + "/".join(r["expected_family"])) if r["expected_catalogable"] else "not catalogable"
            lines.append(f"| {r['file']} | {exp} | {r['archetype'] or 'not catalogable'} | {r['rotational']} | "
                         f"{', '.join(f'{k} {v:.2f}' for k, v in r['confidence'].items())} |")
        lines.append("")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
