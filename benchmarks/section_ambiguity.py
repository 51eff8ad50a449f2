"""How far the top section of a random product lies from the nearest section of a neighbouring
archetype: where two archetypes differ only in their section, that distance is all there is
for the classifier (and the measurement) to tell them apart.

    python benchmarks/section_ambiguity.py [--n 500] [--seed 0]

Pairs compared (each product against every section of the other archetypes, same width and
depth, same centre):
  040101 (one-profile flat-top linear bottle, superellipse of exponent 2-5)
         against the boxes 020101 / 020102 (a rectangle with corners of any radius, 0 included);
  020102 (rounded-edge box) and 020101 (sharp box) against the superellipses of exponent 2-5
         (every one-profile flat-top linear bottle of that width and depth).
The distance is the Hausdorff distance of the two sections (`catalog.sections.convex_distance`,
their support functions), minimised over the other archetype's free parameter. Printed per pair:
the median and quartiles, the share of products within 1 mm and within the catalog's visible size
(`catalog.params.visible_mm`: what the sampling predicates ask any other distinguishing feature to
show), and the size of one pixel of the classifier's input at that product (its largest extent x
`PAD` / `INPUT`).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import catalog  # noqa: E402
from catalog.params import visible_mm  # noqa: E402
from catalog.sections import Rect, RoundedRect, SuperEllipse, convex_distance  # noqa: E402
from pipeline.classify import preprocess  # noqa: E402

LINEAR_EXPONENTS = (2.0, 5.0)  # the squareness range of the one-profile linear bottles


def _nearest(distance, lo: float, hi: float) -> float:
    """The least of ``distance(x)`` over [lo, hi] (bounded Brent; the distance to the rounded
    rectangles is convex in the radius, the max of |affine| functions of it)."""
    from scipy.optimize import minimize_scalar

    res = minimize_scalar(distance, bounds=(lo, hi), method="bounded", options={"xatol": 1e-3})
    return float(min(res.fun, distance(lo), distance(hi)))


def to_boxes(a: float, b: float, n: float) -> float:
    """Distance of the superellipse (a, b, n) to the nearest rectangle of corner radius 0..min(a, b)."""
    own = SuperEllipse(a, b, n)
    return _nearest(lambda r: convex_distance(own, RoundedRect(a, b, r) if r > 0 else Rect(a, b)), 0.0, min(a, b))


def to_bottles(a: float, b: float, r: float) -> float:
    """Distance of the rounded rectangle (a, b, r) to the nearest superellipse of exponent 2..5."""
    own = RoundedRect(a, b, r) if r > 0 else Rect(a, b)
    return _nearest(lambda n: convex_distance(own, SuperEllipse(a, b, n)), *LINEAR_EXPONENTS)


def survey(code: str, n: int, seed: int) -> dict:
    arch = catalog.get(code)
    rng = np.random.default_rng(seed)
    d, vis, px = [], [], []
    for _ in range(n):
        p = arch.sample(rng)
        if code.startswith("04"):
            a, b, h = p["width_0"] / 2, p["depth_0"] / 2, p["height"]
            d.append(to_boxes(a, b, p["squareness"]))
        else:
            a, b, h = p["width"] / 2, p["depth"] / 2, p["height"]
            d.append(to_bottles(a, b, p.get("corner_radius", 0.0)))
        largest = max(2 * a, 2 * b, h)
        vis.append(visible_mm(largest))
        px.append(largest * preprocess.PAD / preprocess.INPUT)
    d, vis, px = np.array(d), np.array(vis), np.array(px)
    q1, med, q3 = np.percentile(d, [25, 50, 75])
    return {"code": code, "n": n, "median": med, "q1": q1, "q3": q3, "within_1mm": float((d < 1.0).mean()),
            "within_visible": float((d < vis).mean()), "input_px_mm": float(np.median(px))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=500, help="random products per archetype")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    against = {"040101": "the boxes' sections (020101/020102)", "020102": "the superellipses of 040101",
               "020101": "the superellipses of 040101"}
    print("| archetype | against | median distance (quartiles), mm | within 1 mm | within the visible size | "
          "classifier input pixel, mm (median) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for code, what in against.items():
        r = survey(code, a.n, a.seed)
        print(f"| {code} | {what} | {r['median']:.2f} ({r['q1']:.2f}-{r['q3']:.2f}) | {100 * r['within_1mm']:.0f}% | "
              f"{100 * r['within_visible']:.0f}% | {r['input_px_mm']:.2f} |")


if __name__ == "__main__":
    main()
