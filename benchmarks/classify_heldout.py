"""The shipped cascade on a held-out set of any seed and size, with confidence intervals.

    .venv/bin/python benchmarks/classify_heldout.py [--seed 20261214] [--per-class 50] [--negatives N]
                                                    [--work /tmp/classify-heldout] [--workers 2]
                                                    [--aug-seed 12345] [--models DIR] [--docs docs]
                                                    [--box-wear 1.0 --families 02]

`station train` measures its models on 50 products per first-level class (seed 20261214, the
issue's test). At that size one product of the 400 bottles is a quarter of a point, and the
95% interval of a figure near 98% spans about three points. This renders another held-out set
the same way (`dataset.generate`: one tilted rendering per product, seeds drawn from --seed,
which must differ from the models' training seeds), runs the shipped cascade on it exactly as
`station train`'s evaluation does (`evaluate.evaluate`: one fixed augmentation per product from
--aug-seed) and prints, with Wilson 95% intervals: first level of families 04/05, six-digit
code, catalogable or not, macro family; then every first-level error of families 04/05 with
its confidence. The rendered set is kept under --work (keyed by seed and size) for reruns.
With --docs, the same is written to DOCS/classifier/heldout-<seed>-<per-class>.md, and the figures
with the models' checksums to the .json beside it, which `station train`'s report
(docs/classifier.md) lists while its models are those files.
With --box-wear, that share of the boxes is deformed like handled cartons (`wear.worn_box`, as
`station train --box-wear` trains on); with --families, only those macro families' products of
the same plan are rendered (no negatives): `--box-wear 1 --families 02` measures the boxes worn.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from training import dataset, evaluate, report  # noqa: E402
from pipeline.classify.runtime import MODELS_DIR, Cascade, load_manifest  # noqa: E402

FIGURES = (("first_level_04_05", "first level, families 04/05"), ("code", "six-digit code"),
           ("catalogable", "catalogable or not"), ("family", "macro family"))


def training_seeds(manifest: dict) -> set[int]:
    """Data seeds the models were trained on (the shared network's, the profile network's and the
    section cue's calibration)."""
    seeds = set()
    for rec in (manifest.get("training") or {}, (manifest.get("profile_net") or {}).get("training") or {},
                manifest.get("section") or {}):
        if "data_seed" in rec:
            seeds.add(int(rec["data_seed"]))
    return seeds


def error_pairs(rows: list[dict]) -> str:
    """The wrong products' first levels, "truth -> result x count", commonest first ("none")."""
    pairs = Counter(f"{r['truth'][:4]} -> {r['first_level'] or 'not catalogable'}" for r in rows)
    return ", ".join(f"{k} x {v}" for k, v in pairs.most_common()) or "none"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=20261214, help="held-out data seed (not a training seed)")
    ap.add_argument("--per-class", type=int, default=50, help="products per first-level class")
    ap.add_argument("--negatives", type=int, default=None, help="not-catalogable products (default dataset.heldout_negatives: 2.1 x --per-class)")
    ap.add_argument("--aug-seed", type=int, default=12345, help="seed of the one augmentation per product")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--work", type=Path, default=Path("/tmp/classify-heldout"))
    ap.add_argument("--models", type=Path, default=MODELS_DIR)
    ap.add_argument("--docs", type=Path, help="write DOCS/classifier/heldout-<seed>-<per-class>.md")
    ap.add_argument("--box-wear", type=float, default=0.0, help="share of the boxes worn (0-1)")
    ap.add_argument("--families", default="", help="comma-separated macro families to keep (e.g. 02)")
    args = ap.parse_args()
    if args.per_class < 1:
        ap.error(f"--per-class must be at least 1, got {args.per_class}")
    if not 0.0 <= args.box_wear <= 1.0:
        ap.error(f"--box-wear must be a share between 0 and 1, got {args.box_wear}")
    families = tuple(f.strip() for f in args.families.split(",") if f.strip())
    negatives = args.negatives if args.negatives is not None else dataset.heldout_negatives(args.per_class)
    manifest = load_manifest(args.models, verify=True)
    used = training_seeds(manifest)
    if args.seed in used:
        ap.error(f"--seed {args.seed} is a training data seed of {args.models} ({sorted(used)}): a held-out set must be unseen")
    if families:
        negatives = 0
    tag = (f"-wear{args.box_wear:g}" if args.box_wear else "") + (f"-fam{'_'.join(families)}" if families else "")
    folder = args.work / f"seed{args.seed}-{args.per_class}-{negatives}{tag}"
    npz = folder / "dataset.npz"
    if not npz.is_file():
        t0 = time.time()
        dataset.generate_heldout(folder, args.seed, args.per_class, negatives, workers=args.workers,
                                 log=lambda s: print(s, flush=True), box_wear=args.box_wear,
                                 families=families or None)
        print(f"rendered {folder} in {time.time() - t0:.0f} s", flush=True)
    res = evaluate.evaluate(Cascade.load(args.models), npz, seed=args.aug_seed)
    m = res["metrics"]
    scope = (f"the products of families {', '.join(families)} of a plan of {args.per_class} per first-level class"
             if families else f"{args.per_class} products per first-level class and {negatives} not catalogable")
    worn = f", {args.box_wear:.0%} of its boxes worn (`wear.worn_box`)" if args.box_wear else ""
    lines = [f"Held-out set: seed {args.seed}, {scope} ({m['products']} products){worn}, one tilted rendering each, "
             f"augmentation seed {args.aug_seed}; "
             "models " + ", ".join(f"{name} ({rec['sha256'][:12]})" for name, rec in sorted(manifest["files"].items()))
             + f", trained on data seeds {', '.join(map(str, sorted(used)))}.", "",
             "| figure | right | share | 95% interval (Wilson) |", "| --- | --- | --- | --- |"]
    for key, label in FIGURES:
        k, n, share = m[key]
        if not n:  # a set of some families only: no bottles, say
            continue
        lo, hi = evaluate.wilson_interval(k, n)
        lines.append(f"| {label} | {k} / {n} | {100 * share:.2f}% | {100 * lo:.2f}-{100 * hi:.2f}% |")
    errors = [r for r in res["rows"] if r["truth"] and r["truth"][:2] in ("04", "05") and r["first_level"] != r["truth"][:4]]
    lines += ["", f"First-level errors of families 04/05 ({len(errors)}): {error_pairs(errors)}.", ""]
    if errors:
        lines += ["| product | truth | result | first-level confidence | sent to review |", "| --- | --- | --- | --- | --- |"]
        for r in errors:
            lines.append(f"| {r['product']} | {r['truth']} | {r['archetype'] or 'not catalogable'} | "
                         f"{r['confidence'].get('first_level', '-')} | {'yes' if r['needs_review'] else 'no'} |")
    fam_err = [r for r in res["rows"] if r["truth"] and (r["archetype"] or "")[:2] != r["truth"][:2]]
    lines += [f"Macro-family errors ({len(fam_err)}): {error_pairs(fam_err)}."]
    text = "\n".join(lines)
    print(text)
    if args.docs:
        out = args.docs / "classifier" / f"heldout-{args.seed}-{args.per_class}{tag}.md"
        out.parent.mkdir(parents=True, exist_ok=True)
        flags = (f" --box-wear {args.box_wear:g}" if args.box_wear else "") + (f" --families {','.join(families)}"
                                                                              if families else "")
        out.write_text(f"# Classifier on a held-out set\n\nWritten by `benchmarks/classify_heldout.py --seed {args.seed} "
                       f"--per-class {args.per_class}{flags}`.\n\n{text}\n")
        out.with_suffix(".json").write_text(json.dumps({
            "seed": args.seed, "per_class": args.per_class, "negatives": negatives, "aug_seed": args.aug_seed,
            **({"box_wear": args.box_wear} if args.box_wear else {}), **({"families": list(families)} if families else {}),
            "files": {name: rec["sha256"] for name, rec in manifest["files"].items()},
            "section": report.section_signature(manifest), "metrics": m}, indent=1) + "\n")
        print(f"wrote {out} and {out.with_suffix('.json').name}")


if __name__ == "__main__":
    main()
