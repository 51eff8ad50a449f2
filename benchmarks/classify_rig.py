"""The cascade on synthetic products as a station sees them: captured, reconstructed, projected.

    .venv/bin/python benchmarks/classify_rig.py [--per-class 4] [--negatives 8] [--seed 91] [--rig ci]
                                                [--voxel 1.0] [--work /tmp/classify-rig]
                                                [--models DIR ...] [--docs docs]

The held-out set (`benchmarks/classify_heldout.py`) is drawn from the exact meshes. Here random
products (`dataset.plan`: --per-class of every first-level class, families 04/05 partly
rotational, and --negatives not-catalogable shapes; data seed --seed, never a training seed) are
captured by the simulated rig (--rig), reconstructed by the calibrated visual hull (--voxel mm)
and projected by the views stage at 0.2 mm per pixel, as a job of the station would be; the jobs
are kept under --work for reruns. Each models folder (--models, repeatable; default the shipped
models) classifies every job; printed per models folder: catalogable, macro family, first level
and six-digit code right, overall and per family, and the products it got wrong. With --docs the
table goes to DOCS/classifier/rig.md.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.classify import Cascade, read_silhouettes, views_scale  # noqa: E402
from training import dataset  # noqa: E402
from training.train import training_seeds  # noqa: E402


def run_job(job: Path, spec: dataset.ProductSpec, rig: str, voxel_mm: float, clip_silhouettes: bool = False,
            keep_images: bool = False) -> float:
    """Capture, reconstruct and project one product into `job` (skipped when its views exist); seconds.
    Unless `keep_images`, the capture's images and the masks go once the views are made (a default-rig
    job holds about 290 MB of them; the views, the truth and the reconstruction stay)."""
    import shutil

    from pipeline.reconstruct import ReconstructConfig, reconstruct
    from pipeline.views import ViewsConfig, make_views
    from sim.capture import simulate_capture

    if (job / "views" / "views.json").is_file():
        return 0.0
    t0 = time.time()
    job.mkdir(parents=True, exist_ok=True)
    dataset.build_mesh(spec).export(job / "product.ply")
    simulate_capture(job / "capture", job / "product.ply", rig=rig, seed=spec.seed % (1 << 30), depth=False)
    reconstruct(job / "capture", job, ReconstructConfig(voxel_mm=voxel_mm, clip_silhouettes=clip_silhouettes))
    make_views(job, ViewsConfig(color=False))
    if not keep_images:
        for d in (job / "capture" / "images", job / "capture" / "background", job / "capture" / "truth" / "masks",
                  job / "reconstruct" / "masks"):
            shutil.rmtree(d, ignore_errors=True)
    return time.time() - t0


def wrong(r: dict) -> bool:
    """A product the cascade got wrong: its catalogable decision, or (catalogable) its code."""
    return not r["catalogable_right"] or bool(r["code"] and r["got"] != r["code"])


def score(rows: list[dict]) -> dict:
    cat = [r for r in rows if r["code"]]
    return {"products": len(rows), "catalogable": sum(r["catalogable_right"] for r in rows),
            "family": sum(r["got"] is not None and r["got"][:2] == r["code"][:2] for r in cat),
            "first_level": sum(r["got"] is not None and r["got"][:4] == r["code"][:4] for r in cat),
            "code": sum(r["got"] == r["code"] for r in cat), "catalogable_products": len(cat)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--per-class", type=int, default=4, help="products of each first-level class")
    ap.add_argument("--negatives", type=int, default=8, help="not-catalogable products")
    ap.add_argument("--seed", type=int, default=91)
    ap.add_argument("--rig", default="ci", help="simulated rig preset")
    ap.add_argument("--voxel", type=float, default=1.0, help="reconstruction voxel, mm")
    ap.add_argument("--clip-silhouettes", action="store_true", help="reconstruct with ReconstructConfig.clip_silhouettes "
                    "(keep such jobs under their own --work)")
    ap.add_argument("--keep-images", action="store_true", help="keep each job's capture images and masks (about 290 MB "
                    "a job on the default rig)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/classify-rig"))
    ap.add_argument("--models", type=Path, action="append", help="models folder (repeatable; default: the shipped models)")
    ap.add_argument("--docs", type=Path, help="write DOCS/classifier/rig.md")
    a = ap.parse_args()
    if a.per_class < 1 or a.negatives < 0:
        ap.error(f"--per-class must be at least 1 and --negatives at least 0, got {a.per_class} and {a.negatives}")
    if a.seed in training_seeds(1):
        ap.error(f"--seed {a.seed} is a training seed of the shipped run: choose another")
    specs = dataset.plan(a.seed, a.per_class, a.negatives)
    jobs = []
    for spec in specs:
        job = a.work / a.rig / f"{spec.code or spec.kind}-{a.seed}-{spec.index}"
        dt = run_job(job, spec, a.rig, a.voxel, a.clip_silhouettes, a.keep_images)
        if dt:
            print(f"  {job.name}: captured, reconstructed and projected in {dt:.0f} s", flush=True)
        jobs.append((spec, job))
    tables = []
    for models in a.models or [None]:
        cas = Cascade.load(models) if models else Cascade.load()
        rows = []
        for spec, job in jobs:
            r = cas.classify(read_silhouettes(job / "views"), views_scale(job / "views", "top"))
            rows.append({"job": job.name, "code": spec.code, "kind": spec.kind, "got": r.archetype,
                         "catalogable_right": r.catalogable == (spec.code is not None)})
        name = str(models) if models else "shipped models"
        tot = score(rows)
        print(f"{name}: catalogable {tot['catalogable']}/{tot['products']}, family {tot['family']}/"
              f"{tot['catalogable_products']}, first level {tot['first_level']}/{tot['catalogable_products']}, "
              f"code {tot['code']}/{tot['catalogable_products']}")
        for r in filter(wrong, rows):
            print(f"   {r['job']:28s} got {r['got']}")
        lines = [f"| family | products | catalogable | family right | first level right | code right |",
                 "| --- | --- | --- | --- | --- | --- |"]
        for fam in sorted({(r["code"] or "--")[:2] for r in rows}):
            sub = score([r for r in rows if (r["code"] or "--")[:2] == fam])
            if fam == "--":
                lines.append(f"| not catalogable | {sub['products']} | {sub['catalogable']} | | | |")
            else:
                n = sub["catalogable_products"]
                lines.append(f"| {fam} | {n} | {sub['catalogable']}/{n} | {sub['family']}/{n} | "
                             f"{sub['first_level']}/{n} | {sub['code']}/{n} |")
        n = tot["catalogable_products"]
        lines.append(f"| all | {tot['products']} | {tot['catalogable']}/{tot['products']} | {tot['family']}/{n} | "
                     f"{tot['first_level']}/{n} | {tot['code']}/{n} |")
        bottles = [r for r in rows if r["code"] and r["code"][:2] in ("04", "05")]
        fl = sum(r["got"] is not None and r["got"][:4] == r["code"][:4] for r in bottles)
        lines += ["", f"First level of families 04/05: {fl}/{len(bottles)}. Wrong (truth: result): "
                  + (", ".join(f"{r['job']}: {r['got'] or 'not catalogable'}" for r in filter(wrong, rows))
                     or "none") + "."]
        print("\n".join(lines))
        tables.append((name, lines))
    if a.docs:
        out = a.docs / "classifier" / "rig.md"
        out.parent.mkdir(parents=True, exist_ok=True)
        head = (f"# The cascade through the simulated rig\n\nWritten by `benchmarks/classify_rig.py`: "
                f"{len(specs)} random products (data seed {a.seed}: {a.per_class} per first-level class, "
                f"{a.negatives} not catalogable) captured by the `{a.rig}` rig, reconstructed at {a.voxel} mm "
                f"voxels and projected at 0.2 mm per pixel, then classified.\n")
        body = "\n".join(f"\n## {name}\n\n" + "\n".join(lines) + "\n" for name, lines in tables)
        out.write_text(head + body)
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
