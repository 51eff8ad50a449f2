"""Every archetype measured on the rig's own views: random products of each archetype captured by
the simulated rig, run through the station's chain, and fitted with their true code too.

    .venv/bin/python benchmarks/measure_rig.py [--per-archetype 10] [--seed 611] [--rig default]
                                               [--codes 020104,010102] [--work /tmp/measure-rig]
                                               [--docs docs] [--report-only]

For each of the catalog's 36 archetypes, --per-archetype products with parameters drawn by the
archetype's own sampler (data seed --seed; never a training seed: training uses 1-3, the held-out
sets 20261214, 4242, 31337, 777 and 91-93) are captured by the simulated rig (--rig, default: the
station's), and processed as `station process` processes them (reconstruct, views, classify,
measure with the classifier's candidates, model, validate against the truth mesh). The product's
true archetype is then measured on the same views (`pipeline.measure.measure_candidate`) and
its model built and compared with the truth mesh, as the model stage would pose it.

Each product keeps, under --work/<code>/<i>/: its capture's rig.json, capture.json and truth
(the images and masks go once the views are made), the job's stage folders, and ``row.json``:
the classifier's candidates, every candidate's measurement entry (the features the candidate
choice weighs: probability, profile and top residuals, parameter count, features shown,
parameters out of range, or the error), the chain's choice and deviation, and the true code's fit
and deviation. A product whose ``row.json`` exists is not run again (--remeasure runs the
kept products again from the measure stage): the rows are the calibration
and evaluation set of the candidate choice (`pipeline.measure.choice`).

Printed (and with --docs written to DOCS/measure-rig.md): per archetype, the true code's fit RMS
(median, 95th percentile, share under 0.6 mm with its Wilson 95% interval) and deviation of the
truth mesh to the model (median of the per-product medians and means), and the chain's six-digit
code, first level and family right; overall the same.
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: Fit RMS (mm) under which an archetype fits its own product (the bar: 95% of its products).
FIT_BAR_MM = 0.6
#: Choice probabilities under which --evaluate-choice counts the products sent to review.
REVIEW_THRESHOLDS = (0.5, 0.7, 0.8, 0.9, 0.95)


def _drop_images(root: Path) -> None:
    for d in (root / "capture" / "images", root / "capture" / "background", root / "capture" / "truth" / "masks",
              root / "capture" / "truth" / "depth", root / "job" / "reconstruct" / "masks"):
        shutil.rmtree(d, ignore_errors=True)


def _read(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def true_fit(job: Path, code: str, truth_mesh: Path) -> dict:
    """The product measured as its true archetype on the job's views: its candidate entry, and
    the deviation of the truth mesh to the model posed as the model stage poses it."""
    import trimesh

    from pipeline.measure import MeasureConfig, measure_candidate
    from pipeline.measure.silhouette import load_views
    from pipeline.model import model_from_measurements
    from pipeline.validate import deviation

    views = load_views(job / "views")
    t0 = time.perf_counter()
    doc, entry = measure_candidate(views, code, 1.0, MeasureConfig())
    out = {"entry": entry, "seconds": round(time.perf_counter() - t0, 3), "needs_review": doc["needs_review"],
           "review_reasons": doc["review_reasons"]}
    model, notes = model_from_measurements(doc, solid=False)
    pose = np.asarray(_read(job / "views" / "views.json").get("pose_in_rig", np.eye(4).tolist()), float)
    shift = np.eye(4)
    shift[:2, 3] = doc["silhouette"]["centre_offset_mm"]
    ref = trimesh.load(truth_mesh, force="mesh", process=False).copy()
    ref.apply_transform(np.linalg.inv(pose @ shift))
    _, stats = deviation(ref, model.mesh)
    out["deviation_mm"] = {k[:-3]: round(v, 4) for k, v in stats.items() if k.endswith("_mm")}
    out["build_notes"] = notes
    return out


def remeasure(job: Path, from_stage: str = "measure") -> dict:
    """The chain again from ``from_stage`` (``measure``, or ``classify``) on a job whose views
    (and classification) are kept (the measurement, the candidate choice, the review or the
    model changed): the job's new report."""
    from pipeline.stage import write_json
    from station.stages import STAGES, PipelineOptions, compose_report

    names = [st.name for st in STAGES]
    later = STAGES[names.index(from_stage):]
    for st in later:
        shutil.rmtree(job / st.name, ignore_errors=True)
    (job / "report.json").unlink(missing_ok=True)
    settings = PipelineOptions()
    for st in later:
        st.run(job, settings)
    report = compose_report(job, STAGES[1:])
    write_json(job / "report.json", report)
    return report


def run_product(root: Path, code: str, params: dict, seed: int, rig: str, again: bool = False,
                from_stage: str = "measure") -> dict:
    """Capture and process one product into ``root`` (with ``again``, from the measure stage on
    a product already run); its row (also written to row.json)."""
    from sim.capture import simulate_capture
    from station.process import process_capture
    from station.rig import keep_frame

    row: dict = {"code": code, "params": params, "seed": seed, "rig": rig}
    cap, job = root / "capture", root / "job"
    t0 = time.perf_counter()
    try:
        if again:
            report = remeasure(job, from_stage)
        else:
            if not (cap / "capture.json").is_file():
                shutil.rmtree(root, ignore_errors=True)
                simulate_capture(cap, code, rig=rig, seed=seed, params=params, depth=False, on_frame=keep_frame)
            row["capture_s"] = round(time.perf_counter() - t0, 3)
            report = process_capture(cap, job)
        row.update(ok=True, catalogable=report.get("catalogable"), archetype=report.get("archetype"),
                   needs_review=report.get("needs_review"), review_reasons=report.get("review_reasons"),
                   timings_s=report.get("timings_s"),
                   deviation_mm={k[:-3]: v for k, v in (report.get("validation") or {}).items() if k.endswith("_mm")})
    except Exception as exc:  # noqa: BLE001 - a product that fails is a row with its error
        row.update(ok=False, error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc(limit=8))
    row["candidates"] = _read(job / "classify" / "classification.json").get("candidates") or []
    row["fits"] = (_read(job / "measure" / "stage.json").get("results") or {}).get("candidates") or []
    if (job / "views" / "views.json").is_file():
        try:
            row["true"] = true_fit(job, code, cap / "truth" / "mesh.ply")
        except Exception as exc:  # noqa: BLE001
            row["true"] = {"error": f"{type(exc).__name__}: {exc}"}
    row["seconds"] = round(time.perf_counter() - t0, 3)
    if again:
        row["rerun"] = from_stage
    _drop_images(root)
    (root / "row.json").write_text(json.dumps(row, indent=1, default=float))
    return row


def plan(per: int, seed: int, codes: list[str] | None) -> list[tuple[str, int, dict, int]]:
    """(code, index, parameters, capture seed) of every product: the same for any --codes subset
    or --per-archetype count (each product's parameters and seed depend on its code and index)."""
    import catalog

    out = []
    # one product of every archetype, then a second of each, ...: a run cut short is still uniform
    for i in range(per):
        for arch in catalog.archetypes():
            if codes and arch.code not in codes:
                continue
            rng = np.random.default_rng([seed, int(arch.code), i])
            params = {k: float(v) for k, v in arch.sample(rng).items()}
            out.append((arch.code, i, params, (seed * 1_000_003 + zlib.crc32(f"{arch.code}/{i}".encode())) % 2**31))
    return out


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    from training.evaluate import wilson_interval

    return wilson_interval(k, n, z)


def _share(k: int, n: int) -> str:
    if not n:
        return "-"
    lo, hi = wilson(k, n)
    return f"{k}/{n} ({100 * k / n:.0f}%, {100 * lo:.0f}-{100 * hi:.0f}%)"


def table(rows: list[dict]) -> list[str]:
    """The per-archetype markdown table and the overall lines."""
    import catalog

    lines = ["| archetype | products | true code: fit RMS median / p95 (mm) | fit under 0.6 mm | deviation median / mean (mm) | chain: code / first level / family |",
             "| --- | --- | --- | --- | --- | --- |"]
    allf, alld, chain = [], [], [0, 0, 0, 0]
    for arch in catalog.archetypes():
        rs = [r for r in rows if r["code"] == arch.code]
        if not rs:
            continue
        fit = [r["true"]["entry"]["profile_rms_mm"] for r in rs if "entry" in r.get("true", {})]
        dev = [r["true"]["deviation_mm"] for r in rs if "deviation_mm" in r.get("true", {})]
        ok = [r for r in rs if r.get("ok")]
        c = [sum((r.get("archetype") or "")[:n] == r["code"][:n] for r in ok) for n in (6, 4, 2)]
        allf += fit
        alld += dev
        chain = [chain[0] + c[0], chain[1] + c[1], chain[2] + c[2], chain[3] + len(rs)]
        under = sum(f < FIT_BAR_MM for f in fit)
        lines.append(f"| {arch.code} {arch.name} | {len(rs)} | "
                     + (f"{np.median(fit):.3f} / {np.percentile(fit, 95):.3f}" if fit else "-") + " | "
                     + _share(under, len(rs)) + " | "
                     + (f"{np.median([d['median'] for d in dev]):.3f} / {np.mean([d['mean'] for d in dev]):.3f}" if dev else "-")
                     + f" | {c[0]} / {c[1]} / {c[2]} of {len(rs)} |")
    n = len(rows)
    under = sum(f < FIT_BAR_MM for f in allf)
    lines += ["", f"- all {n} products: the true code fits under {FIT_BAR_MM} mm RMS for {_share(under, n)}"
              + (f"; fit RMS median {np.median(allf):.3f} mm" if allf else "")
              + (f"; deviation median of medians {np.median([d['median'] for d in alld]):.3f} mm, mean of means "
                 f"{np.mean([d['mean'] for d in alld]):.3f} mm" if alld else ""),
              f"- the chain (`station process`): six-digit code {_share(chain[0], chain[3])}, first level "
              f"{_share(chain[1], chain[3])}, family {_share(chain[2], chain[3])}"]
    ok = [r for r in rows if r.get("ok")]
    if ok:
        cat = sum(bool(r.get("catalogable")) for r in ok)
        # in review as the station puts a job there: flagged by a stage, or not catalogable
        rev = [r for r in ok if r.get("needs_review") or r.get("catalogable") is False]
        wrong = [r for r in ok if (r.get("archetype") or "") != r["code"]]
        caught = sum(1 for r in wrong if r in rev)
        devs = [r["deviation_mm"]["mean"] for r in ok if (r.get("deviation_mm") or {}).get("mean") is not None]
        lines.append(f"- the chain: catalogable {_share(cat, len(ok))}; needs review {_share(len(rev), len(ok))}; "
                     f"wrong codes sent to review {_share(caught, len(wrong)) if wrong else 'no wrong code'}; "
                     + (f"mean of the per-product mean deviations {np.mean(devs):.3f} mm, median {np.median(devs):.3f} mm "
                        f"over the {len(devs)} products with a model" if devs else "no model validated"))
    fails = [r for r in rows if not r.get("ok")]
    if fails:
        lines.append(f"- failed in the chain: {len(fails)} (" + "; ".join(f"{r['code']}: {r['error'][:120]}" for r in fails[:8]) + ")")
    return lines


def refit(root: Path, codes: set[str]) -> dict:
    """The row of ``root`` with the candidate entries (and the true fit) of archetypes ``codes``
    measured again on its views (the measurement of those archetypes changed); row.json
    rewritten. The chain's own results in the row stay as they were run (``refit`` lists what
    was measured again)."""
    from pipeline.measure import MeasureConfig, measure_candidate
    from pipeline.measure.silhouette import load_views

    row = _read(root / "row.json")
    job = root / "job"
    if not (job / "views" / "views.json").is_file():
        return row
    views = load_views(job / "views")
    done = []
    for i, f in enumerate(row.get("fits") or []):
        if f.get("archetype") in codes:
            try:
                row["fits"][i] = measure_candidate(views, f["archetype"], f.get("p", 0.0), MeasureConfig())[1]
            except Exception as exc:  # noqa: BLE001 - as the stage records a candidate it cannot measure
                row["fits"][i] = {"archetype": f["archetype"], "p": f.get("p", 0.0), "error": f"{type(exc).__name__}: {exc}"}
            done.append(f["archetype"])
    if row["code"] in codes:
        try:
            row["true"] = true_fit(job, row["code"], root / "capture" / "truth" / "mesh.ply")
        except Exception as exc:  # noqa: BLE001
            row["true"] = {"error": f"{type(exc).__name__}: {exc}"}
        done.append("true")
    row["refit"] = sorted(set(row.get("refit", [])) | set(done))
    (root / "row.json").write_text(json.dumps(row, indent=1, default=float))
    return row


def choice_products(rows: list[dict]) -> list[tuple[list[dict], str]]:
    """(candidate entries the chain measured, true code) of every row that has them."""
    return [(r["fits"], r["code"]) for r in rows if r.get("fits")]


def fit_choice_file(rows: list[dict], path: Path, seed: int, rig: str, command: str) -> dict:
    """Fit the candidate choice on ``rows`` and write it to ``path`` (choice.json)."""
    from pipeline.measure.choice import FEATURES, fit_choice

    w, fig = fit_choice(choice_products(rows))
    doc = {"features": list(FEATURES), "weights": [round(float(x), 5) for x in w],
           "calibration": {"data_seed": seed, "rig": rig, "products_with_candidates": len(choice_products(rows)),
                           **fig},
           "command": command, "written": time.strftime("%Y-%m-%d")}
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return doc


def evaluate_choice(rows: list[dict], choice_file: str = "") -> list[str]:
    """The candidate choice (calibrated, where choice.json exists, and hand-weighted) on the
    rows' saved candidate entries: six-digit code, first level and family right, and how often
    the true code was among the measured candidates."""
    from pipeline.measure import MeasureConfig, candidate_order, choice_probability, measure_candidates_pruned

    out = []
    prods = choice_products(rows)
    among = sum(any(x.get("archetype") == c and "rms_mm" in x for x in f) for f, c in prods)
    out.append(f"- true code among the measured candidates: {_share(among, len(prods))}")
    for how, rule in (("calibrated", True), ("calibrated", False), ("weighted", True), ("weighted", False)):
        cfg = MeasureConfig(choice=how, choice_file=choice_file, range_rule=rule)
        got, measured, total, wrong, unsure = [], 0, 0, [], []
        for f, c in prods:
            order = candidate_order(f, cfg)
            if how == "calibrated":
                # the pruned measurement replayed on the saved entries: the candidates it measures
                by = {x["archetype"]: x for x in f}
                _, g = measure_candidates_pruned({}, [x["archetype"] for x in f], {x["archetype"]: x.get("p", 0.0) for x in f},
                                                 cfg, measure_batch=lambda b: ([None] * len(b), [by[k] for k in b]))
                measured += sum("skipped" not in x for x in g)
                total += len(g)
                po = candidate_order(g, cfg)
                if po and po[0] != (order[0] if order else None):
                    wrong.append(c)
                if po and rule:
                    pk = choice_probability(g, po[0], cfg)
                    if pk is not None:
                        unsure.append((pk, g[po[0]]["archetype"] == c))
            got.append((f[order[0]]["archetype"] if order else "") or "")
        r = [sum(g[:n] == c[:n] for g, (_, c) in zip(got, prods)) for n in (6, 4, 2)]
        first = sum((f[0].get("archetype") or "") == c for f, c in prods)
        out.append(f"- choice {how}, range rule {'on' if rule else 'off'}: code {_share(r[0], len(prods))}, first level {_share(r[1], len(prods))}, "
                   f"family {_share(r[2], len(prods))} (the classifier's first candidate: code {first})")
        if total:
            out.append(f"  - measured with pruning: {measured} of {total} candidates ({100 * measured / total:.0f}%); "
                       f"a different choice than measuring every one for {len(wrong)} products")
        if unsure:
            bad = sum(not ok for _, ok in unsure)
            for t in REVIEW_THRESHOLDS:
                sent = [ok for pk, ok in unsure if pk < t]
                out.append(f"  - review below a choice probability of {t:g}: {_share(len(sent), len(unsure))} of the products, "
                           f"{_share(sum(not ok for ok in sent), bad) if bad else 'no wrong code'} of the wrong codes")
            unsure = []
    return out


#: Mean deviation (mm) of the truth mesh to the chain's model over which --evaluate-review counts
#: a model as poor (whatever its code).
REVIEW_DEVIATION_MM = 1.0


def review_rows(rows: list[dict]) -> list[tuple[np.ndarray, bool, bool, dict]]:
    """(review features, poor model, code wrong, row) of every row the chain measured among
    candidates: the features the measure stage weighs (`pipeline.measure.review.features`), read
    from the row's job folder; poor is a wrong six-digit code or a mean deviation over
    `REVIEW_DEVIATION_MM`."""
    from pipeline.measure.review import features

    out = []
    for r in rows:
        job = Path(r.get("_root", "")) / "job"
        res = _read(job / "measure" / "stage.json").get("results") or {}
        if not r.get("ok") or not r.get("catalogable") or not res.get("candidates"):
            continue
        fits = res["candidates"]
        k = next((i for i, f in enumerate(fits) if f.get("archetype") == res.get("chosen") and "profile_rms_mm" in f), None)
        if k is None:
            continue
        x = features(fits, k, res.get("choice_p"), _read(job / "classify" / "classification.json").get("confidence"),
                     _read(job / "measure" / "measurements.json").get("measurements"))
        code_wrong = r.get("archetype") != r["code"]
        dev = (r.get("deviation_mm") or {}).get("mean")
        out.append((x, code_wrong or (isinstance(dev, (int, float)) and dev > REVIEW_DEVIATION_MM), code_wrong, r))
    return out


def fit_review_file(rows: list[dict], path: Path, seeds: list[int], rig: str, command: str) -> dict:
    """Fit the calibrated review on ``rows`` and write it to ``path`` (review.json)."""
    from pipeline.measure.review import fit_review, to_json

    rr = review_rows(rows)
    model, fig = fit_review(np.stack([x for x, *_ in rr]), np.array([float(c) for *_, c, _ in rr]))
    doc = to_json(model, {"data_seeds": seeds, "rig": rig, **fig}, wrong_model="a wrong six-digit code",
                  command=command, written=time.strftime("%Y-%m-%d"))
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return doc


def evaluate_review(rows: list[dict], review_file: str = "") -> list[str]:
    """The review decision on the rows: the calibrated model (its threshold and a few others)
    and the rules as the rows' chain applied them; the share sent and the wrong codes caught."""
    from pipeline.measure.review import load_review

    model = load_review(review_file or None)
    rr = review_rows(rows)
    if not rr:
        return ["- no product measured among candidates"]
    wrong = [c for *_, c, _ in rr]
    bad = [w for _, w, _, _ in rr]
    out = [f"- {len(rr)} products measured among candidates: wrong codes {sum(wrong)}, poor models "
           f"(a wrong code or a mean deviation over {REVIEW_DEVIATION_MM:g} mm) {sum(bad)}"]

    def line(name: str, sent: list[bool]) -> str:
        cw = sum(s and c for s, c in zip(sent, wrong))
        cb = sum(s and b for s, b in zip(sent, bad))
        return (f"- {name}: needs review {_share(sum(sent), len(sent))}; wrong codes sent "
                f"{_share(cw, sum(wrong)) if any(wrong) else 'none'}; poor models sent {_share(cb, sum(bad)) if any(bad) else 'none'}")

    out.append(line("the rules, as the chain that made the rows applied them", [bool(r.get("needs_review")) for *_, r in rr]))
    if model is None:
        return out + ["- no calibrated review model"]
    p = [model.probability(x) for x, *_ in rr]
    for t in sorted({model.threshold, 0.1, 0.2, 0.3}):
        out.append(line(f"calibrated, review from a probability of {t:.3f}" + (" (the model's threshold)" if t == model.threshold else ""),
                        [q >= t for q in p]))
    return out


def _arguments() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--per-archetype", type=int, default=10)
    ap.add_argument("--seed", default="611", help="data seed (with --report-only, several comma-separated: their rows together)")
    ap.add_argument("--rig", default="default")
    ap.add_argument("--codes", default="", help="comma-separated archetype codes (default: all)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/measure-rig"))
    ap.add_argument("--docs", type=Path, default=None)
    ap.add_argument("--report-only", action="store_true", help="tabulate the rows already under --work")
    ap.add_argument("--fit-choice", type=Path, default=None,
                    help="fit the candidate choice on the rows (their saved candidate entries) and write it here "
                         "(the shipped one: pipeline/measure/choice.json)")
    ap.add_argument("--choice-file", default="", help="the choice model --evaluate-choice weighs with (default: the shipped one)")
    ap.add_argument("--evaluate-choice", action="store_true",
                    help="the candidate choice on the rows' saved candidate entries, calibrated and hand-weighted")
    ap.add_argument("--fit-review", type=Path, default=None,
                    help="fit the calibrated review on the rows (one or more comma-separated --seed, with --report-only) "
                         "and write it here (the shipped one: pipeline/measure/review.json)")
    ap.add_argument("--review-file", default="", help="the review model --evaluate-review weighs with (default: the shipped one)")
    ap.add_argument("--evaluate-review", action="store_true",
                    help="the review decision on the rows: the calibrated model and the rules the rows' chain applied")
    ap.add_argument("--refit-codes", default="",
                    help="comma-separated archetypes whose candidate entries (and true fits) are measured again in the kept rows")
    ap.add_argument("--from-stage", default="measure", choices=("measure", "classify"),
                    help="with --remeasure, the stage the chain runs again from")
    ap.add_argument("--remeasure", action="store_true",
                    help="run the products already under --work again from --from-stage (their views kept); a "
                         "product already run again from there is skipped")
    return ap.parse_args()


def _run_items(a: argparse.Namespace, items) -> list[dict]:
    """Every planned product run (or its row read, or refitted), as the options say."""
    rows = []
    t0 = time.time()
    for k, (data_seed, (code, i, params, seed)) in enumerate(items):
        root = a.work / f"seed{data_seed}-{a.rig}" / code / f"{i:02d}"
        done = (root / "row.json").is_file()
        if done and a.refit_codes:
            rows.append({**refit(root, set(a.refit_codes.split(","))), "_root": str(root)})
            continue
        if a.report_only or (done and not a.remeasure):
            if done:
                rows.append({**_read(root / "row.json"), "_root": str(root)})
            continue
        if a.remeasure and (not done or _read(root / "row.json").get("rerun") == a.from_stage):
            continue            # not run yet (or still running), or already run again from there
        r = run_product(root, code, params, seed, a.rig, again=a.remeasure, from_stage=a.from_stage)
        rows.append({**r, "_root": str(root)})
        t = r.get("true", {})
        print(f"[{k + 1}/{len(items)}] {code}/{i}: chain {r.get('archetype') or r.get('error', '')[:60]}, "
              f"true fit {t.get('entry', {}).get('profile_rms_mm', float('nan')):.3f} mm, "
              f"deviation {t.get('deviation_mm', {}).get('mean', float('nan')):.3f} mm ({r['seconds']:.0f} s, "
              f"{time.time() - t0:.0f} s in all)", flush=True)
    return rows


def main() -> None:
    a = _arguments()
    from training.train import training_seeds

    seeds = [int(x) for x in str(a.seed).split(",") if x]
    if len(seeds) != 1 and not a.report_only:
        sys.exit("several --seed values only with --report-only")
    if set(seeds) & {s for t in (1, 2, 3) for s in training_seeds(t)}:
        sys.exit(f"--seed {a.seed}: a training seed; choose another")
    if a.fit_choice is not None and len(seeds) != 1:
        sys.exit("--fit-choice fits on the rows of one data seed")
    codes = [c for c in a.codes.split(",") if c] or None
    items = [(s_, it) for s_ in seeds for it in plan(a.per_archetype, s_, codes)]
    rows = _run_items(a, items)
    lines = ["# Every archetype on the rig's own views", "",
             f"Written by `benchmarks/measure_rig.py --per-archetype {a.per_archetype} --seed {a.seed} --rig {a.rig}`"
             f" ({len(rows)} products; data seed {a.seed}, never used for training or tuning). Each product is captured by "
             f"the simulated `{a.rig}` rig, processed as `station process` processes it, and measured with its true "
             "code on the same views; the deviation is of the truth mesh's vertices to that model.", ""] + table(rows)
    if a.fit_choice is not None:
        doc = fit_choice_file(rows, a.fit_choice, seeds[0], a.rig, "benchmarks/measure_rig.py " + " ".join(sys.argv[1:]))
        print(f"wrote {a.fit_choice}: {doc['calibration']}")
    if a.fit_review is not None:
        doc = fit_review_file(rows, a.fit_review, seeds, a.rig, "benchmarks/measure_rig.py " + " ".join(sys.argv[1:]))
        print(f"wrote {a.fit_review}: {doc['calibration']}")
    if a.evaluate_review or a.fit_review is not None:
        lines += ["", "The review decision on these products:", ""] + evaluate_review(rows, str(a.fit_review or a.review_file or ""))
    if a.evaluate_choice or a.fit_choice is not None:
        lines += ["", "The candidate choice on these products' saved candidates:", ""] + evaluate_choice(
            rows, str(a.fit_choice or a.choice_file or ""))
    print("\n".join(lines))
    if a.docs is not None:
        (a.docs / "measure-rig.md").write_text("\n".join(lines) + "\n")
        print(f"wrote {a.docs / 'measure-rig.md'}")


if __name__ == "__main__":
    main()
