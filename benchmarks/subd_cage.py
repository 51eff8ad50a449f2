"""Distance of each archetype's subdivision cage limit surface to its CAD surface.

    python benchmarks/subd_cage.py [--samples N] [--seed S] [--step MM] [--levels K] [--codes C ...]

For every archetype at its defaults, and for N random parameter sets per macro family (archetype
and parameters drawn from `--seed`): the cage (`catalog.subd.subd_cage`), once interpolating
the quad mesh's vertices and once fitted to the CAD surface as well; its limit surface sampled
after K subdivision steps and measured against the CAD surface sampled `--step` mm apart on
its own surface parameters (`catalog.subd_check.CadReference`). Prints markdown tables (max
and 95th percentile, mm; "CAD to limit" is the largest distance of points spread over the CAD
surface to the limit surface) and exits 1 when a default's fitted limit surface lies more than
0.2 mm from the CAD surface anywhere.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import catalog  # noqa: E402
from catalog.subd import subd_cage  # noqa: E402
from catalog.subd_check import CadReference, cage_deviation  # noqa: E402

TARGET_MM = 0.2


def measure(model, step: float, levels: int) -> dict:
    """Cage sizes and deviations of one model, interpolating and fitted."""
    ref = CadReference(model, step=step)
    t0 = time.perf_counter()
    plain = subd_cage(model)
    t_plain = time.perf_counter() - t0
    t0 = time.perf_counter()
    fitted = subd_cage(model, reference=ref.nearest)
    t_fit = time.perf_counter() - t0
    d0, d1 = cage_deviation(plain, ref, levels), cage_deviation(fitted, ref, levels)
    return {"vertices": len(fitted.vertices), "faces": len(fitted.faces), "creases": len(fitted.creases),
            "plain": d0, "fitted": d1, "t_plain": t_plain, "t_fit": t_fit}


def row(label: str, r: dict) -> str:
    d0, d1 = r["plain"], r["fitted"]
    return (f"| {label} | {r['faces']} | {r['creases']} | {d0.max_mm:.3f} / {d0.p95_mm:.3f} | "
            f"{d1.max_mm:.3f} / {d1.p95_mm:.3f} | {d1.back_max_mm:.3f} | {r['t_plain']:.2f} / {r['t_fit']:.2f} |")


HEADER = ["| {what} | cage faces | creases | interpolating: max / p95 mm | fitted: max / p95 mm | "
          "fitted, CAD to limit: max mm | time s (interp. / fitted) |", "|---|---|---|---|---|---|---|"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=3, help="random parameter sets per macro family")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--step", type=float, default=0.5, help="spacing of the CAD surface samples, mm")
    ap.add_argument("--levels", type=int, default=4, help="subdivision steps of the measured limit sampling")
    ap.add_argument("--codes", nargs="*", help="only these archetypes (defaults only)")
    args = ap.parse_args()
    codes = args.codes or catalog.codes()
    worst = 0.0
    print("\n".join(h.format(what="archetype (defaults)") for h in HEADER))
    for code in codes:
        r = measure(catalog.build(code), args.step, args.levels)
        worst = max(worst, r["fitted"].max_mm)
        print(row(code, r), flush=True)
    if not args.codes and args.samples:
        rng = np.random.default_rng(args.seed)
        print()
        print("\n".join(h.format(what="random sample") for h in HEADER))
        for fam in catalog.FAMILIES:
            pool = catalog.archetypes(fam)
            for i in range(args.samples):
                arch = pool[int(rng.integers(len(pool)))]
                params = arch.sample(rng)
                print(row(f"{arch.code} #{i}", measure(arch.build(params), args.step, args.levels)), flush=True)
    print(f"\nworst fitted max over the defaults: {worst:.3f} mm (target under {TARGET_MM} mm)")
    return 0 if worst < TARGET_MM else 1


if __name__ == "__main__":
    raise SystemExit(main())
