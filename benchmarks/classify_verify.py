"""The station's archetype choice on held-out synthetic products: the classifier's candidates,
each measured on the product's metric views, the best fit kept (as the measurement stage does
it), against the classifier's first choice alone.

    python benchmarks/classify_verify.py [--seed 20261214] [--per-class 50] [--limit N] [--workers 2]
                                         [--families 04,05] [--neighbour-candidates 2] [--save FILE]

Products: the held-out plan of `station train` (`training.dataset.plan`, same seed and
size as its held-out set, so the same products), catalogable ones of ``--families``, standing
upright on their base (the held-out images lean by up to 3 degrees). For each: the views stage's
metric views (0.2 mm/px, product frame by `product_pose`, `pipeline.measure.synthetic.write_views`),
which both the classifier and the measurement read; the cascade's candidates (as the classify
stage lists them: 5, the best code of every macro family they leave out, and the profile-count
neighbours of the first two, ``--neighbour-candidates``); every
candidate measured (`pipeline.measure.measure`, the top outline residual combined as in
`measure_views`) and one chosen (`choose_candidate`). Prints first-level and code accuracy of
the classifier's first choice and of the chosen candidate, per first-level class, and the
median seconds of the verification per product. These are exact views: a reconstruction's
hull adds its own errors (`station bench` measures the whole chain).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def one(spec, neighbours: int = 2) -> dict:
    import catalog  # noqa: F401  (loads the archetypes in the worker)
    from pipeline.classify import ClassifyConfig, cascade_for, read_silhouettes
    from pipeline.measure import MeasureConfig, choose_candidate, measure_candidate
    from pipeline.measure.silhouette import load_views
    from pipeline.measure.synthetic import write_views
    from pipeline.views.orient import product_pose
    from training import dataset

    # upright: a product stands on its base on the plate (the held-out set's images lean by up
    # to 3 degrees; a leaning product's silhouettes are not the archetype's, and the measurement
    # fits them as badly as the product is tilted)
    mesh = dataset.build_mesh(spec)
    m = mesh.copy()
    m.apply_transform(np.linalg.inv(product_pose(m)))
    cfg = MeasureConfig()
    fits = []
    with tempfile.TemporaryDirectory() as td:
        # the views stage's silhouettes (0.2 mm/px), which the classify stage reads too
        write_views(m, Path(td), names=("front", "right", "top", "bottom", "front_right"))
        res = cascade_for(ClassifyConfig(neighbour_candidates=neighbours)).classify(read_silhouettes(Path(td)))
        codes = [res.archetype] if res.archetype else []
        codes += [c["archetype"] for c in res.candidates if c.get("archetype") and c["archetype"] not in codes]
        probs = {c["archetype"]: c["p"] for c in res.candidates if c.get("archetype")}
        t0 = time.perf_counter()
        views = load_views(Path(td))
        for c in codes:
            try:
                fits.append(measure_candidate(views, c, probs.get(c, 0.0), cfg)[1])
            except Exception as exc:  # as the stage: a candidate that cannot be measured is left out
                fits.append({"archetype": c, "error": str(exc)})
    chosen = fits[choose_candidate(fits, cfg)]["archetype"] if fits else None
    return {"truth": spec.code, "first": res.archetype, "chosen": chosen, "seconds": time.perf_counter() - t0,
            "in_candidates": spec.code in codes, "fits": fits}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=20261214)
    ap.add_argument("--per-class", type=int, default=50)
    ap.add_argument("--negatives", type=int, default=105, help="as the held-out plan (only the catalogable ones are run)")
    ap.add_argument("--families", default="04,05")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--limit", type=int, default=0, help="at most this many products per first-level class (0: all)")
    ap.add_argument("--save", type=Path, help="write every product's candidate fits to this JSON file")
    ap.add_argument("--neighbour-candidates", type=int, default=2,
                    help="profile-count neighbours of the first candidates to measure too (0: the baseline without)")
    a = ap.parse_args()
    from training import dataset

    fams = a.families.split(",")
    specs = [s for s in dataset.plan(a.seed, a.per_class, a.negatives) if s.code and s.code[:2] in fams]
    if a.limit:
        seen: dict[str, int] = {}
        keep = []
        for s in specs:
            seen[s.code[:4]] = seen.get(s.code[:4], 0) + 1
            if seen[s.code[:4]] <= a.limit:
                keep.append(s)
        specs = keep
    with ProcessPoolExecutor(a.workers) as pool:
        rows = list(pool.map(partial(one, neighbours=a.neighbour_candidates), specs, chunksize=4))
    if a.save:
        import json

        a.save.write_text(json.dumps(rows, indent=1))
    by: dict[str, list] = {}
    for r in rows:
        by.setdefault(r["truth"][:4], []).append(r)

    def acc(rs, key, n):
        return sum((r[key] or "")[:n] == r["truth"][:n] for r in rs)

    print(f"{'first level':>12} {'n':>4} {'classifier first level':>24} {'chosen first level':>20} {'classifier code':>16} {'chosen code':>12}")
    for fl, rs in sorted(by.items()):
        print(f"{fl:>12} {len(rs):4d} {acc(rs, 'first', 4):24d} {acc(rs, 'chosen', 4):20d} {acc(rs, 'first', 6):16d} {acc(rs, 'chosen', 6):12d}")
    n = len(rows)
    print(f"all {n}: first level {acc(rows, 'first', 4) / n:.1%} -> {acc(rows, 'chosen', 4) / n:.1%}; "
          f"code {acc(rows, 'first', 6) / n:.1%} -> {acc(rows, 'chosen', 6) / n:.1%}; "
          f"truth among the candidates {sum(r['in_candidates'] for r in rows) / n:.1%}; "
          f"verification median {statistics.median(r['seconds'] for r in rows):.2f} s per product")


if __name__ == "__main__":
    main()
