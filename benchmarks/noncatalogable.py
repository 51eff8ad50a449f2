"""Not-catalogable products through the station's chain: figurines, toys, cups with a handle.

    .venv/bin/python benchmarks/noncatalogable.py [--per-kind 6] [--seed 621] [--rig default]
                                                  [--kinds mug,duck] [--work /tmp/noncatalogable]
                                                  [--report-only] [--remeasure] [--docs docs]

Products of two sets of kinds are captured by the simulated rig (--rig) and processed as
`station process` processes them (reconstruct, views, classify, measure with the classifier's
candidates, model, validate):

- the kinds of the training's negative class (`training.shapes.KINDS`), drawn afresh from data
  seed --seed (never a training seed);
- kinds no training or calibration has seen (`training.heldout_shapes.HELD_OUT_KINDS`: cups with a
  handle, toy cars, dumbbells, ducks, star prisms, ring stackers, bananas).

A product is right when the chain calls it not catalogable (the classifier, or the measure
stage when no archetype fits its silhouettes). Each product keeps, under --work/<kind>/<i>/:
its product mesh, the capture's rig.json, capture.json and truth (the images go), the job's
stage folders and ``row.json`` (the decision, the archetype where one was chosen, the chosen
candidate's fit, the review flag, or the error). A product whose ``row.json`` exists is not run
again. Printed (and with --docs written to DOCS/noncatalogable.md): per kind, the share called
not catalogable with its Wilson 95% interval and the archetypes the others were taken for.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
import traceback
import zlib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from training.heldout_shapes import HELD_OUT_KINDS, held_out  # noqa: E402
from measure_rig import _drop_images, _read, _share, remeasure  # noqa: E402


def product_mesh(kind: str, rng: np.random.Generator):
    from training.shapes import KINDS, negative

    if kind in KINDS:
        return negative(rng, kind)[1]
    return held_out(rng, kind)


def run_product(root: Path, kind: str, seed: int, rig: str, again: bool = False) -> dict:
    """Capture and process one product of ``kind`` into ``root`` (with ``again``, from the
    classify stage on a product already run); its row (also row.json)."""
    from sim.capture import simulate_capture
    from station.process import process_capture
    from station.rig import keep_frame

    row: dict = {"kind": kind, "held_out": kind in HELD_OUT_KINDS, "seed": seed, "rig": rig}
    cap, job = root / "capture", root / "job"
    t0 = time.perf_counter()
    try:
        if again:
            report = remeasure(job, "classify")
        elif not (cap / "capture.json").is_file():
            shutil.rmtree(root, ignore_errors=True)
            root.mkdir(parents=True)
            mesh = product_mesh(kind, np.random.default_rng(seed))
            mesh.export(root / "product.ply")
            simulate_capture(cap, root / "product.ply", rig=rig, seed=seed, depth=False, on_frame=keep_frame)
        if not again:
            report = process_capture(cap, job)
        row.update(ok=True, catalogable=report.get("catalogable"), archetype=report.get("archetype"),
                   needs_review=report.get("needs_review"), review_reasons=report.get("review_reasons"),
                   confidence=report.get("confidence"))
    except Exception as exc:  # noqa: BLE001 - a product that fails is a row with its error
        row.update(ok=False, error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc(limit=8))
        report = _read(job / "report.json")
        row.update(catalogable=report.get("catalogable"), archetype=report.get("archetype"))
    cls = _read(job / "classify" / "classification.json")
    row["classifier"] = {"catalogable": cls.get("catalogable"), "archetype": cls.get("archetype"),
                         "confidence": cls.get("confidence"), "candidates": cls.get("candidates")}
    res = _read(job / "measure" / "stage.json").get("results") or {}
    row["measure"] = {k: res.get(k) for k in ("chosen", "choice_p", "review_p", "rms_mm", "catalogable", "not_catalogable",
                                              "closest_archetype", "candidates") if k in res}
    row["seconds"] = round(time.perf_counter() - t0, 3)
    _drop_images(root)
    (root / "row.json").write_text(json.dumps(row, indent=1, default=float))
    return row


def plan(per: int, seed: int, kinds: list[str]) -> list[tuple[str, int, int]]:
    """(kind, index, seed) of every product, one of every kind then a second of each, ... (a run
    cut short is still uniform); each product's seed depends on its kind and index only."""
    return [(k, i, (seed * 1_000_003 + zlib.crc32(f"{k}/{i}".encode())) % 2**31)
            for i in range(per) for k in kinds]


def table(rows: list[dict]) -> list[str]:
    from collections import Counter

    lines = ["| kind | held out of training | products | called not catalogable | taken for | sent to review |",
             "|---|---|---|---|---|---|"]
    kinds = sorted({r["kind"] for r in rows}, key=lambda k: (k in HELD_OUT_KINDS, k))
    for kind in kinds:
        sub = [r for r in rows if r["kind"] == kind]
        right = sum(1 for r in sub if r.get("catalogable") is False)
        taken = Counter(r.get("archetype") or "?" for r in sub if r.get("catalogable") is not False)
        rev = sum(1 for r in sub if r.get("catalogable") is not False and r.get("needs_review"))
        lines.append(f"| {kind} | {'yes' if kind in HELD_OUT_KINDS else 'no'} | {len(sub)} | {_share(right, len(sub))} | "
                     f"{', '.join(f'{c} x{n}' for c, n in taken.most_common()) or '-'} | "
                     f"{rev} of {len(sub) - right} |")
    lines.append("")
    for name, sub in (("kinds of the training's negative class", [r for r in rows if not r["held_out"]]),
                      ("held-out kinds", [r for r in rows if r["held_out"]]), ("all", rows)):
        if not sub:
            continue
        right = sum(1 for r in sub if r.get("catalogable") is False)
        by_cls = sum(1 for r in sub if (r.get("classifier") or {}).get("catalogable") is False)
        errs = sum(1 for r in sub if not r.get("ok"))
        passed = sum(1 for r in sub if r.get("catalogable") is not False and not r.get("needs_review"))
        lines.append(f"- {name}: called not catalogable {_share(right, len(sub))} (by the classifier {by_cls}, "
                     f"by the measure stage {right - by_cls}); called catalogable and not sent to review: {passed}; "
                     f"stage errors: {errs}")
    return lines


def main() -> None:
    from training.shapes import KINDS
    from training.train import training_seeds

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--per-kind", type=int, default=6)
    ap.add_argument("--seed", type=int, default=621)
    ap.add_argument("--rig", default="default")
    ap.add_argument("--kinds", default="", help="comma-separated kinds (default: every training and held-out kind)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/noncatalogable"))
    ap.add_argument("--docs", type=Path, default=None)
    ap.add_argument("--report-only", action="store_true", help="tabulate the rows already under --work")
    ap.add_argument("--remeasure", action="store_true",
                    help="run the products already under --work again from the classify stage (their views kept)")
    a = ap.parse_args()
    if a.seed in {s for t in (1, 2, 3) for s in training_seeds(t)}:
        sys.exit(f"--seed {a.seed}: a training seed; choose another")
    every = list(KINDS) + list(HELD_OUT_KINDS)
    kinds = [k for k in a.kinds.split(",") if k] or every
    unknown = [k for k in kinds if k not in every]
    if unknown:
        sys.exit(f"--kinds: unknown {', '.join(unknown)}; expected some of {', '.join(every)}")
    rows, t0 = [], time.time()
    items = plan(a.per_kind, a.seed, kinds)
    for n, (kind, i, seed) in enumerate(items):
        root = a.work / f"seed{a.seed}-{a.rig}" / kind / f"{i:02d}"
        done = (root / "row.json").is_file()
        if a.report_only or (done and not a.remeasure):
            if done:
                rows.append(_read(root / "row.json"))
            continue
        if a.remeasure and not (root / "job" / "classify" / "stage.json").is_file():
            continue
        r = run_product(root, kind, seed, a.rig, again=a.remeasure)
        rows.append(r)
        print(f"[{n + 1}/{len(items)}] {kind}/{i}: "
              f"{'not catalogable' if r.get('catalogable') is False else r.get('archetype') or r.get('error', '')[:60]}"
              f"{' (review)' if r.get('needs_review') else ''} ({r['seconds']:.0f} s, {time.time() - t0:.0f} s in all)",
              flush=True)
    lines = ["# Not-catalogable products through the chain", "",
             f"Written by `benchmarks/noncatalogable.py --per-kind {a.per_kind} --seed {a.seed} --rig {a.rig}` "
             f"({len(rows)} products; data seed {a.seed}, never used for training or tuning). Each product is "
             f"captured by the simulated `{a.rig}` rig and processed as `station process` processes it.", ""] + table(rows)
    print("\n".join(lines))
    if a.docs is not None:
        (a.docs / "noncatalogable.md").write_text("\n".join(lines) + "\n")
        print(f"wrote {a.docs / 'noncatalogable.md'}")


if __name__ == "__main__":
    main()
