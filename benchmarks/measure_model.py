"""Measurement + modeling accuracy and speed on synthetic products with known parameters,
and on the catalogable real scans.

    python benchmarks/measure_model.py [--per-family 50] [--seed 0] [--real DIR] [--families 01,02]

For each macro family: `--per-family` random archetypes of the family with random parameters
(fixed seed; families 04 and 05 also rotational ones, a fifth of them); each product's views
rendered in the product frame at 0.2 mm/px; measured with its true code; the model built
(mesh and GLB, no STEP). Prints per family the parameter error (median, 95th percentile, mm)
and the reference-to-model deviation (median and mean of the per-product medians and means,
mm), the share of products flagged for review, and the median measure + model time.
Acceptance: parameter error median < 0.3 mm and p95 < 1.0 mm; deviation median < 0.3 mm and
mean < 0.5 mm; measure + model < 1 s median (wall-clock; the CPU time of the process is printed
beside it, the figure that compares on a machine whose cores are shared).

With `--real DIR` (a folder with manifest.json, e.g. validation/real-scans), the
catalogable YCB scans (and with `--kit` the catalogable KIT ones) are put in the product frame
as the views stage puts a reconstruction (`pipeline.views.orient.product_pose`), measured with
the codes below and compared with the scan.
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
from pipeline.measure import measure  # noqa: E402
from pipeline.measure.silhouette import load_views  # noqa: E402
from pipeline.measure.synthetic import write_views  # noqa: E402
from pipeline.model import model_from_measurements, write_glb  # noqa: E402
from pipeline.validate import deviation  # noqa: E402

#: Real scans and the archetype an operator would give them (rotational where the top is round).
REAL = [
    ("YcbCrackerBox.ply", "020101", None),
    ("YcbCrackerBox.ply", "020201", None),
    ("YcbTomatoSoupCan.ply", "040101", True),
    ("YcbMustardBottle.ply", "050102", None),
    ("YcbMustardBottle.ply", "050302", None),
    ("YcbMustardBottle.ply", "040502", None),
]


def one(code: str, params: dict | None, mesh, rotational, work: Path) -> dict:
    write_views(mesh, work)
    views = load_views(work)
    t0, c0 = time.perf_counter(), time.process_time()
    doc = measure(views, code, rotational=rotational)
    model, _ = model_from_measurements(doc, solid=False)
    m = model.mesh
    write_glb(m, work / "model.glb")
    t, cpu = time.perf_counter() - t0, time.process_time() - c0
    # the model stands on the silhouettes' axis (as the model stage's pose_in_rig says)
    m = m.copy()
    m.apply_translation([*doc["silhouette"]["centre_offset_mm"], 0.0])
    _, dev = deviation(mesh, m)
    err, worst, diffs = [], None, {}
    if params is not None:
        arch = catalog.get(code)
        diffs = {k: doc["parameters"][k] - v for k, v in params.items() if arch.schema[k].unit == "mm"}
        err = [abs(v) for v in diffs.values()]
        worst = max(diffs.items(), key=lambda kv: abs(kv[1]))
    return {"err": err, "worst": worst, "diffs": diffs, "code": code, "rotational": bool(doc["rotational"]), "dev": dev, "time": t, "cpu": cpu, "review": doc["needs_review"], "rms": doc["refinement"]["rms_mm"],
            "triangles": len(m.faces), "glb_bytes": (work / "model.glb").stat().st_size}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-family", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--families", default="01,02,03,04,05")
    ap.add_argument("--real", type=Path, default=None)
    ap.add_argument("--real-only", action="store_true", help="only the real scans")
    ap.add_argument("--kit", action="store_true", help="with --real: also the catalogable KIT scans (best archetype of their family)")
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    rows = []
    wanted = [] if a.real_only else a.families.split(",")
    # every family draws its products from the one random stream in catalog order, the families
    # left out too: a family's products are the same whichever families are run
    for fam in (["01", "02", "03", "04", "05"] if wanted else []):
        archs = catalog.archetypes(fam)
        res = []
        for i in range(a.per_family):
            arch = archs[int(rng.integers(len(archs)))]
            rot = bool(arch.can_rotate and rng.random() < 0.2)
            p = arch.sample(rng, rotational=rot)
            if fam not in wanted:
                continue
            model = arch.build(p, rotational=rot)
            with tempfile.TemporaryDirectory() as td:
                try:
                    r = one(arch.code, dict(model.params), model.mesh, rot, Path(td))
                except Exception as exc:  # counted, not hidden
                    print(f"  {arch.code} #{i}: FAILED {type(exc).__name__}: {exc}")
                    continue
            res.append(r)
            if r["worst"] is not None and abs(r["worst"][1]) > 1.0:
                print(f"  {arch.code}{' rotational' if rot else ''} #{i}: {r['worst'][0]} off by {r['worst'][1]:+.2f} mm "
                      f"(fit rms {r['rms']:.3f} mm, review {r['review']})", flush=True)
        if fam not in wanted:
            continue
        errs = np.concatenate([r["err"] for r in res]) if res else np.zeros(1)
        med = [r["dev"]["median_mm"] for r in res]
        mean = [r["dev"]["mean_mm"] for r in res]
        row = {
            "family": fam, "n": len(res),
            "param_err_median": float(np.median(errs)), "param_err_p95": float(np.percentile(errs, 95)),
            "dev_median": float(np.median(med)), "dev_mean": float(np.mean(mean)),
            "review": sum(r["review"] for r in res), "time_median_s": statistics.median(r["time"] for r in res),
            "cpu_median_s": statistics.median(r["cpu"] for r in res),
            "max_triangles": max(r["triangles"] for r in res), "max_glb_kB": max(r["glb_bytes"] for r in res) / 1024,
        }
        p95 = row["param_err_p95"]
        over: dict[str, int] = {}
        for r in res:  # which parameters make the tail (name without its profile index)
            for k, v in r["diffs"].items():
                if abs(v) > p95:
                    key = k.rstrip("0123456789").rstrip("_")
                    over[key] = over.get(key, 0) + 1
        row["over_p95"] = dict(sorted(over.items(), key=lambda kv: -kv[1]))
        rows.append(row)
        print(f"family {fam}: n={row['n']} param error median {row['param_err_median']:.3f} mm p95 {row['param_err_p95']:.3f} mm | "
              f"deviation median {row['dev_median']:.3f} mm mean {row['dev_mean']:.3f} mm | review {row['review']} | "
              f"measure+model median {row['time_median_s']:.2f} s ({row['cpu_median_s']:.2f} s CPU) | max {row['max_triangles']} tris {row['max_glb_kB']:.0f} kB\n"
              f"  errors over the p95, by parameter: {row['over_p95']}", flush=True)
    if a.real is not None:
        import trimesh

        from pipeline.views.orient import product_pose

        for name, code, rot in REAL:
            mesh = trimesh.load(a.real / name, force="mesh")
            # into the product frame as the views stage puts a reconstruction: upright, the
            # footprint's principal axis along X (a scan's own frame need not be)
            mesh.apply_transform(np.linalg.inv(product_pose(mesh)))
            with tempfile.TemporaryDirectory() as td:
                r = one(code, None, mesh, rot, Path(td))
            d = r["dev"]
            print(f"{name} as {code}{' rotational' if rot else ''}: deviation median {d['median_mm']:.3f} mean {d['mean_mm']:.3f} "
                  f"p95 {d['p95_mm']:.3f} max {d['max_mm']:.3f} mm | fit rms {r['rms']:.3f} mm | review {r['review']} | {r['time']:.2f} s")
        if a.kit:
            kit(a.real, product_pose)


def kit(real: Path, product_pose) -> None:
    """The catalogable KIT scans of the manifest: each measured with every archetype of the
    families the manifest gives it (rotational as it says), the archetype whose model fits the
    silhouettes best (least refinement residual) kept, as an operator choosing the family
    would get."""
    import json

    import trimesh

    items = json.loads((real / "manifest.json").read_text())["items"]
    for it in items:
        if it["source"] != "KIT" or not it["catalogable"]:
            continue
        mesh = trimesh.load(real / it["file"], force="mesh")
        mesh.apply_transform(np.linalg.inv(product_pose(mesh)))
        best = None
        with tempfile.TemporaryDirectory() as td:
            write_views(mesh, Path(td))
            views = load_views(Path(td))
            for fam in it["family"]:
                for arch in catalog.archetypes(fam):
                    rot = bool(it["rotational"] and arch.can_rotate)
                    try:
                        doc = measure(views, arch.code, rotational=rot)
                    except Exception as exc:  # counted, not hidden
                        print(f"  {it['file']} as {arch.code}: FAILED {type(exc).__name__}: {exc}")
                        continue
                    if best is None or doc["refinement"]["rms_mm"] < best["refinement"]["rms_mm"]:
                        best = doc
        if best is None:
            continue
        m, _ = model_from_measurements(best, solid=False)
        m = m.mesh.copy()
        m.apply_translation([*best["silhouette"]["centre_offset_mm"], 0.0])
        _, d = deviation(mesh, m)
        print(f"{it['file']} (families {','.join(it['family'])}) best as {best['archetype']}{' rotational' if best['rotational'] else ''}: "
              f"deviation median {d['median_mm']:.3f} mean {d['mean_mm']:.3f} p95 {d['p95_mm']:.3f} mm | "
              f"fit rms {best['refinement']['rms_mm']:.3f} mm | review {best['needs_review']}", flush=True)


if __name__ == "__main__":
    main()
