"""Evaluation of a trained cascade (onnxruntime) on a held-out synthetic set, confusion
matrices (plots like the paper's Figure 7) and the report ``classifier.md``."""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.classify import labels, preprocess, section
from pipeline.classify.runtime import Cascade
from training import dataset, section_fit

VIEWS = ("front", "right", "top", "bottom")
NOT_CAT = "not cat."


def evaluate(cascade: Cascade, data_path: Path, variant: int = 1, seed: int = 12345) -> dict[str, Any]:
    """Run the cascade on every product of a dataset (its `variant`-th rendering, tilted when
    1, with one fixed random augmentation: rotation, perspective, noisy edges; profile curves
    scaled and noisy)."""
    data = dataset.load(data_path)
    rng = np.random.default_rng(seed)
    rng_section = np.random.default_rng([seed, 1])  # its own stream: the other augmentations as before
    prod = data["product"]
    rows = []
    t_net = 0.0
    for p in range(len(data["code"])):
        idx = np.flatnonzero(prod == p)
        i = idx[min(variant, len(idx) - 1)]
        cans = {}
        for k, v in enumerate(VIEWS):
            c = dataset.augment(data["images"][i, k], rng)
            cans[v] = c if c.any() else data["images"][i, k]
        feats = preprocess.symmetry_features(cans)
        img = np.stack([preprocess.to_input(cans[v], cascade.size) for v in cascade.views])[None]
        prof = preprocess.condition_profiles(dataset.augment_profiles(data["profiles"][i], rng)[None])
        t0 = time.perf_counter()
        lo = cascade.logits_batch(img, feats[None], prof)
        t_net += time.perf_counter() - t0
        # the top view's support function as a rougher outline gives it (an older set has none)
        sup = section_fit.augment(data["support"][i], rng_section) if "support" in data else None
        res = cascade.decide({k: v[0] for k, v in lo.items()}, cans, feats, prof[0], sup)
        truth = str(data["code"][p]) or None
        rows.append({"product": p, "truth": truth, "kind": str(data["kind"][p]), "catalogable": res.catalogable,
                     "archetype": res.archetype, "first_level": res.first_level, "rotational": res.rotational,
                     "confidence": res.confidence, "needs_review": res.needs_review,
                     "candidates": [c["archetype"] for c in res.candidates]})
    return {"rows": rows, "metrics": metrics(rows), "network_ms_per_product": 1000 * t_net / max(len(rows), 1)}


def _frac(a: list[bool]) -> tuple[int, int, float | None]:
    return int(sum(a)), len(a), (round(float(np.mean(a)), 4) if a else None)


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a share of `k` successes in `n` trials (95% for z = 1.96): how far
    a figure measured on a finite test set can lie from the rate the classifier would show on
    endlessly many products of the same kind."""
    if n <= 0 or not 0 <= k <= n:
        raise ValueError(f"a share needs 0 <= k <= n and n > 0, got k = {k}, n = {n}")
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return float(max(0.0, c - h)), float(min(1.0, c + h))


def metrics(rows: list[dict[str, Any]]) -> dict[str, Any]:
    cat = [r for r in rows if r["truth"]]
    fam45 = [r for r in cat if r["truth"][:2] in ("04", "05")]
    m = {
        "products": len(rows),
        "catalogable": _frac([bool(r["catalogable"]) == bool(r["truth"]) for r in rows]),
        "first_level_04_05": _frac([r["first_level"] == r["truth"][:4] for r in fam45]),
        "first_level_all": _frac([r["first_level"] == r["truth"][:4] for r in cat]),
        "family": _frac([(r["archetype"] or "")[:2] == r["truth"][:2] for r in cat]),
        "code": _frac([r["archetype"] == r["truth"] for r in cat]),
        "rotational": _frac([r["rotational"] == (r["kind"] == "rotational") for r in cat]),
        "needs_review": _frac([r["needs_review"] for r in rows]),
        "right_when_not_review": _frac([(r["archetype"] == r["truth"]) if r["truth"] else (not r["catalogable"])
                                        for r in rows if not r["needs_review"]]),
        "truth_in_candidates_when_review": _frac([r["truth"] in r["candidates"] for r in rows if r["needs_review"]]),
    }
    return m


def confusion(rows: list[dict[str, Any]], key: str, classes: list[str]) -> np.ndarray:
    """(n, n) counts, row = truth, column = prediction; `key` 'first_level' or 'catalogable'."""
    ix = {c: i for i, c in enumerate(classes)}
    M = np.zeros((len(classes), len(classes)), int)
    for r in rows:
        if key == "catalogable":
            t, p = ("catalogable" if r["truth"] else NOT_CAT), ("catalogable" if r["catalogable"] else NOT_CAT)
        elif key == "first_level":
            t = r["truth"][:4] if r["truth"] else NOT_CAT
            p = r["first_level"] or NOT_CAT
        else:
            t, p = r["truth"] or NOT_CAT, r["archetype"] or NOT_CAT
        if t in ix:
            M[ix[t], ix.get(p, ix.get(NOT_CAT, 0))] += 1
    return M


def plot_confusion(M: np.ndarray, classes: list[str], title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(classes)
    fig, ax = plt.subplots(figsize=(max(4, 0.45 * n + 2), max(3.5, 0.45 * n + 1.5)), dpi=110)
    ax.imshow(M, cmap="Blues")
    for i in range(n):
        for j in range(n):
            if M[i, j]:
                ax.text(j, i, str(M[i, j]), ha="center", va="center", fontsize=7,
                        color="white" if M[i, j] > M.max() / 2 else "black")
    ax.set_xticks(range(n), classes, rotation=90, fontsize=7)
    ax.set_yticks(range(n), classes, fontsize=7)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_confusions(rows: list[dict[str, Any]], out_dir: Path) -> dict[str, str]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fl = list(labels.first_levels())
    fl45 = [c for c in fl if c[:2] in ("04", "05")]
    figs = {}
    specs = [("catalogable", "catalogable", ["catalogable", NOT_CAT], "stage 1: catalogable or not"),
             ("first_level_04_05", "first_level", fl45,
              "stage 2: first-level features of families 04 and 05 (cf. paper Fig. 7)"),
             ("first_level", "first_level", fl + [NOT_CAT], "stage 2: family and first level (whole cascade)"),
             ("code", "code", list(labels.all_codes()) + [NOT_CAT], "whole cascade: six-digit code")]
    for name, key, classes, title in specs:
        M = confusion([r for r in rows if key != "first_level" or name != "first_level_04_05"
                       or (r["truth"] or "")[:2] in ("04", "05")], key, classes)
        f = out_dir / f"confusion_{name}.png"
        plot_confusion(M, classes, title, f)
        figs[name] = f.name
    return figs


# Measured while choosing the inputs (see the report's "Design measurements").
DEVIATION_ROWS = [
    "| 0402 | 7.1 | 16% | 33% | 10.0 | 0% |",
    "| 0403 | 5.4 | 24% | 46% | 7.4 | 0% |",
    "| 0404 | 4.5 | 30% | 58% | 7.1 | 0% |",
    "| 0405 | 3.1 | 48% | 76% | 5.6 | 0% |",
    "| 0501 | 5.9 | 22% | 42% | 8.1 | 0% |",
    "| 0502 | 5.2 | 27% | 48% | 7.3 | 0% |",
    "| 0503 | 4.0 | 34% | 61% | 6.8 | 0% |",
]
DRAWS_REJECTED = ("010101 12%, 010102 10%, 020102 41%, 020103 24%, 020104 4%, 020201 32%, 030102 25%, 040102 6%, "
                  "0402xx 21-26%, 0403xx 38-43%, 0404xx 50-60%, 0405xx 78-80%, 0501xx 34-48%, 0502xx 50-64%, "
                  "0503xx 72-81%")
VERIFY_ROWS = [
    "| held-out seed 20261214, 400 products: first level | 82.5% (330/400) | 99.0% (396/400) |",
    "| the same, six-digit code | 82.0% (328/400) | 98.8% (395/400) |",
    "| its first 25 products per class (weights chosen on them): first level / code | 165 / 164 of 200 | 199 / 199 of 200 |",
    "| its other 25 per class: first level / code | 165 / 164 of 200 | 197 / 196 of 200 |",
    "| seed 4242 (used for nothing else), 200 products: first level / code | 172 / 169 of 200 | 195 / 194 of 200 (97.5% / 97.0%) |",
    "| the same 400 with the profile-count neighbours of the first two candidates measured too: first level / code | 330 / 328 | 398 / 398 of 400 (99.5% / 99.5%) |",
    "| seed 4242 with the neighbours | 172 / 169 | 198 / 198 of 200 (99.0% / 99.0%) |",
    "| seed 31337 (fresh), 200 products, without / with the neighbours: first level / code | 169 / 165 | 200 / 199 and 200 / 199 of 200 |",
    "| seed 31337 with the neighbours, the cascade with its first profile network (8,000 bottles per class, one network): first level / code | 192 / 187 | 198 / 197 of 200 (99.0% / 98.5%) |",
    "| seed 31337 with the neighbours, the cascade with its second profile network (16,000 bottles per class, two networks averaged): first level / code | 197 / 192 | 198 / 197 of 200 (99.0% / 98.5%) |",
    "| seed 31337 with the neighbours, the cascade with its third profile network (32,000 bottles per class, three networks averaged): first level / code | 199 / 194 | 198 / 197 of 200 (99.0% / 98.5%) |",
    "| seed 31337 with the neighbours, this cascade (its profile network: 32,000 bottles per class, five networks averaged): first level / code | 200 / 195 | 198 / 197 of 200 (99.0% / 98.5%) |",
]
VERIFY_NOTES = [
    "The weights were chosen on the previous model's candidates: on the first 25 products per class of",
    "the held-out plan and on 200 products of seed 777. Over 15-30 for the profile residual and 2-3 for",
    "the top outline's, the choice moved by at most 2 products of 400. The nesting tolerance was added",
    "after the other 25 per class showed three such ties, each fitted within 0.0015 mm. Before, one combined",
    "residual with 4 per mm was used. It was set on reconstructions, and it fixed only 8 of the 28",
    "first-level errors of the previous model on the first 200 products. There, the top outline's",
    "residual (0.1-0.4 mm even for the right archetype) drowned the profiles' (0.002-0.05 mm).",
    "Added after these figures: a candidate whose measured parameters do not show its archetype's",
    "defining features (the catalog's sampling predicate: a bulging box measured with 1 mm bulges)",
    "is left out when another candidate shows its own (`require_features`). At seed 4242 it left the",
    "code at 194/200 and took the first level from 195 to 194: one true 5-profile bottle measured just",
    "under its predicate. On the 24 reconstructions below, it took the code from 15 to 19 and the",
    "first level from 18 to 22, and lost one family (a tapered-lid box whose own fit failed).",
    "A margin for measurement error (`feature_scale`, the share of the visible size a measured",
    "feature must reach) changed nothing on those 24 reconstructions anywhere from 0.25 to 1; on the",
    "real scans (`station bench --real`) it took a shower gel to its family and a cracker box and a",
    "salt bag out of theirs, so it stays 1.",
    "Unless every candidate that shows its features fits far worse (`feature_release_mm`, 1: by more",
    "than 1 mm of profile residual, the top outline's weighed as in the score): the features are",
    "there, measured just under the catalog's size. Evaluated on the saved fits of every set above",
    "(releases of 0.15, 0.25, 0.4, 0.6, 1 and 2 mm): the exact-view seeds moved by at most one",
    "product; on the 24 reconstructions the family went from 22 to 23 for all of them and the code",
    "fell to 16 and 18 for 0.15 and 0.25 mm and stayed 19 from 0.4 mm on; on the latest run of the",
    "real scans the family went from 10 to 9, 9, 10, 10, 11, 11 of 12 (on an earlier run's fits: 8,",
    "8, 9, 8, 10, 10). So 1 mm was chosen with the real scans in view: they are not an untouched",
    "check of it.",
    "The classifier's probability counts as at least `min_candidate_p` (0.01; before, 1e-6): its",
    "odds are a prior, not a veto. A squeeze tube of the 24 reconstructions of a later run (`station",
    "bench --synthetic 24 --seed 11`, with this code's faster stages) passed the rotational test (its",
    "crimp barely shows in the top outline), so the cascade gave every archetype outside families",
    "04/05 a probability of 0; the tube's own archetype, a family candidate, fitted 0.15 mm RMS against",
    "0.33 for the chosen curved bottle. Evaluated on the saved fits of every set above (floors of",
    "1e-4, 1e-3, 0.003, 0.005, 0.01 and 0.02): the exact-view seeds and the real scans did not move",
    "(one product more at seed 20261214 with 0.02); that run went from 20 to 21 codes of 24 (family",
    "23 to 24) from 0.003 on.",
    "The profile-count neighbours (`neighbour_candidates`, 2: for the first two candidates, the same",
    "family and apical part on one profile more or fewer) were added after the misses above: 7 of the",
    "8 products whose code was not among the candidates lay one profile away from one of the first two.",
    "With them the truth is among the candidates for 99.8% (seed 20261214) and 100% (4242, 31337).",
    "Seed 31337, never looked at before, gave 199/200 with and without them. They add 1.4 candidates",
    "per product: verification median 3.8-4.4 s per product, 4.0 s without them in the same hour.",
    "On the 24 reconstructions and the 12 catalogable real scans below they changed no family and no",
    "right code.",
    "The station's errors left are mostly products whose code is not among the candidates (4 of 5 at",
    "seed 20261214, 3 of 6 at seed 4242): the candidates hold the truth for 99.0% and 98.0% of the",
    "products. Median verification time: 2.8 s per product (5-7 candidates measured).",
    "The stage measures its candidates side by side in two worker processes (`MeasureConfig.workers`,",
    "largest fits first; the same fits as one after the other): on `station bench --synthetic 6",
    "--seed 0` its median went from 4.5 to 2.2 s (7-11 candidates); with the capture's frames handed on too,",
    "the stages after the capture went from 11.4 to 8.6 s.",
    "On reconstructions through the default rig (the 24 products of `station bench --synthetic 24",
    "--seed 11` with the shipped model, their candidates measured again on the same views), the",
    "station's code was right for 14 with the previous model, rule and measurement; for 15 with",
    "this model and the new rule; for 19 with `require_features` as well. These also carry the measurement's new",
    "roof handling: below a cap or a tapered lid, and under a millimetre. Before `require_features`,",
    "three boxes were taken for bulging boxes there: a hull's tents read as 0.3-1.8 mm bulges.",
    "All rows of the table but the last four, and the figures above, are the shared network's candidates",
    "(before the profile network). With the first profile network (8,000 bottles per class), the cascade's own first choice at",
    "seed 31337 rose from 169 to 192 first levels and from 165 to 187 codes of 200, while the station's",
    "choice lost two products (200 to 198 first levels, 199 to 197 codes; the truth among the candidates",
    "for 99.5%): one 0502 and one 0503 bottle went to another candidate. On the real scans",
    "(`station bench --real`) catalogable and family stayed 15/16 and 11/12; two chosen archetypes changed",
    "(a shower gel 050201 to 050301, the fizzy tablets 040401 to 040402), their mean deviations 0.05 and",
    "0.11 mm worse. With the second profile network (16,000 bottles per class) the cascade's own first choice rose again,",
    "to 197 first levels and 192 codes of 200 (exact upright views, so above its held-out figures), and the",
    "station's choice stayed at 198 / 197 (truth among the candidates 99.5%; 10.6 s of verification per",
    "product while other work shared the cores). `station bench --real`: catalogable 15/16 and family",
    "11/12 again, median of medians 0.946 mm and median of means 1.256 mm unchanged; two chosen codes",
    "changed, the large coke bottle 040502 to 050201 (revolved either way: the same deviation) and the",
    "bath detergent 040102 to 040402 (mean deviation 1.388 to 1.321 mm). With the third profile network",
    "(three networks averaged) the cascade's own first choice reached 199 first levels and 194 codes of 200, above the",
    "station's choice for the first level (198, unchanged, as the code at 197; truth among the candidates",
    "99.5%; verification median 3.8 s per product). `station bench --real` on the same captures as with the",
    "previous model: catalogable 15/16, family 11/12, median of medians 0.946 mm and median of means",
    "1.256 mm, all unchanged; one chosen code changed, the large coke bottle 050201 to 040502 (revolved",
    "either way, the same deviation). The cascade alone through the default rig (`benchmarks/classify.py",
    "--rig default`, previous model): catalogable 14/16 and family 9/12, as through the ci rig; the same",
    "three boxes miss (two bulged, slightly tapered cartons taken for curved bottles, and one whose",
    "scanned top is nearly round taken for 040101). With the shipped one (five networks, last row) the cascade's",
    "own first choice gave all 200 first levels and 195 codes; the station's choice stayed at 198 / 197",
    "(truth among the candidates 99.5%; verification median 4.2 s per product).",
]
OPTION_ROWS = [
    "image branch alone (64 x 64 silhouettes, no predicate; the previous model): 24.2% on the whole cascade",
    "image branch + profile branch, slopes linear, 2,450 training images, 10 epochs (9 min): 47.3% "
    "(six-digit code 56.3%)",
    "profile branch alone, slopes linear, 1,800 products of 04/05, 20 epochs: 64%; its errors were mostly "
    "0402 taken for 0401, though a taper of 2% of the height parts the two classes with no overlap",
    "profile branch alone, slopes compressed as asinh(20 x slope), 1,800 products: 80% (20 epochs)",
    "the same with 5,400 products: 86% after 8 epochs (more products help most; the remaining errors are "
    "4 against 5 profiles, and linear against curved at the same count)",
    "both branches, 3,430 training images, 20 epochs (14 min), slopes from the exact covered shares of the "
    "training renders and not smoothed: held-out 70.0% (code 75.8%, catalogable 99.6%), but through the rig "
    "catalogable right for only 9/16 real scans and the macro family for 5/12: the steps of the 0.5 mm/px "
    "binary views of a 2 mm voxel reconstruction read as slope changes the training curves never had. Hence "
    "the Gaussian smoothing before the slopes and the rounding of widths to random pixel grids in training",
    "the profile network alone (the shipped architecture, 20 epochs, its training curves augmented every "
    "batch), trained on 1,400 / 5,600 products of 04/05 from the shipped shared network's training set: "
    "66.5% / 89.5% on the held-out set (augmented), 68.5% / 91.0% on its exact curves; its training loss "
    "fell to 0.05 and 0.02, so it was short of products, not of capacity. Rendered for it alone (front and "
    "right views, 26 ms per product against 180 ms for the shared network's four views and canvases), "
    "22,400 training products (4,000 per class) gave 96.2% on its validation split and, joined to the shared "
    "network, 94.5% on the held-out set (code 93.5%)",
    "the profile network with 44,800 training products (8,000 per class), one network: 97.9% on its validation "
    "split (test 97.5%); joined to the shared network, 95.2% on the held-out set (code 94.0%). With 89,600 "
    "(16,000 per class) each network alone reached 98.5% and 98.7% (torch seeds 0 and 1), and the two averaged "
    "98.8% (the previous network; held-out first level 97.8%, 391/400, code 95.7%)",
    "the profile network with 179,200 training products (32,000 per class, 12 epochs): each network alone 98.9%, "
    "99.0% and 99.0% on its validation split (torch seeds 0, 1, 2); the first two averaged 99.2% (test 99.2%), "
    "held-out first level 98.25% (393/400, code 96.0%); all three averaged 99.22% (test 99.18%, the previous "
    "network), held-out 98.25% (393/400) again, code 96.0%. Its seven first-level errors: three one-profile "
    "flat-top bottles taken for rounded-edge boxes (see the limits below) and four 5-profile curved bottles "
    "taken for 4",
    "the same three and two more (torch seeds 3 and 4, alone 99.0% and 98.9%): four averaged 99.27% on "
    "validation (test 99.25%), five 99.29% (test 99.31%; the shipped network, chosen on validation). Held-out "
    "first level 98.0% (392/400, code 95.8%): the same seven errors and one linear 4-profile bottle taken for "
    "a curved one at 0.51. Averaging the curves' mirror image in as well (centre offsets negated) gave 99.30% "
    "on validation and 99.29% on test with five networks, 99.20% / 99.19% with three: not used. The four "
    "curved bottles each lie within 1.9-2.2 mm (half width or depth) of the closest smooth body through 4 "
    "profiles, under their visible size of 3.0-3.6 mm; so do 6 of the first 10 such products of the held-out "
    "plan, which both models get right",
]


def _met(t: tuple | list | None, target: float) -> str:
    return "not measured" if not t or t[2] is None else ("met" if t[2] >= target else "not met")


def _pct(t: tuple | list | None) -> str:
    if not t or t[2] is None:
        return "-"
    return f"{100 * t[2]:.1f}% ({t[0]}/{t[1]})"


def _minutes_range(seconds: list[float]) -> str:
    """'35 min' or '34-38 min' for a list of durations in seconds."""
    lo, hi = round(min(seconds) / 60), round(max(seconds) / 60)
    return f"{lo} min" if lo == hi else f"{lo}-{hi} min"


def _section_lines(manifest: dict[str, Any]) -> list[str]:
    """classifier.md's lines on the section cue (none without one)."""
    sc = manifest.get("section")
    if not sc:
        return []
    return [
        "- The section cue (`pipeline/classify/section.py`): a one-profile bottle (0401, a superellipse of",
        "  exponent 2-5 extruded) and a box (0201, a rectangle, sharp or with rounded vertical edges) can differ",
        "  by under a millimetre round the corners, below one pixel of the networks' input. The cue fits the",
        "  top view's outline at the views' 0.2 mm per pixel (its width function, the section swept along the",
        "  product's lean) once with a superellipse and once with a rounded rectangle, and a multinomial",
        "  logistic model turns the two residuals and the fitted corner radius into probabilities of a",
        "  superellipse, a rounded and a sharp rectangle; where 0401 and 0201 together hold at least "
        f"{section.MIN_MASS:g} of",
        "  the first-level probability they are multiplied into 0401 against 0201 and into the rounded-edge box",
        "  against the sharp-cornered ones (a product of experts). Calibrated on "
        f"{3 * sc['per_kind']:,} products of its own (data seed",
        f"  {sc['data_seed']}, {sc['per_kind']:,} of each kind: {', '.join(sc['codes']['superellipse'])}; "
        f"{', '.join(sc['codes']['rounded'])}; {', '.join(sc['codes']['sharp'])}), each leaning once, its outline",
        f"  roughened by a smooth error of up to {section_fit.NOISE_PX:g} px RMS (`section_fit.augment`; the held-out "
        "evaluation roughens it too): kind right for "
        f"{100 * sc['accuracy']:.1f}%"
        + (f", {sc['run_seconds']:.0f} s." if sc.get("run_seconds") is not None else "."),
        "  On the views of products captured by the simulated rig and reconstructed (`benchmarks/section_cue.py`,",
        "  [classifier/section-cue.md](classifier/section-cue.md)) it named the kind of 23 of 24 products (bottles",
        "  and sharp boxes 8 of 8 each); a rounded-edge box whose corner radius approaches half its depth is",
        "  nearly a superellipse there too.",
    ]


def _profile_net_lines(manifest: dict[str, Any]) -> list[str]:
    """classifier.md's lines on the cascade's second network (none without one)."""
    pn = manifest.get("profile_net")
    if not pn:
        return []
    t = pn["training"]
    fu = pn.get("fusion", {})

    def pct(x: float | None) -> str:
        return "-" if x is None else f"{100 * x:.1f}%"

    val = ", ".join(f"{r['weight']:g}: {pct(r['accuracy'])}" for r in fu.get("validation", []))
    return [
        f"- Second network, the profile network ({pn['architecture']}; {pn['parameters']:,} parameters; "
        f"`{pn['model']}`): the first level of the bottle families ({', '.join(pn['classes'])}) from the profile "
        "curves alone, trained on its own set of",
        f"  {t['products']:,} products (data seed {t['data_seed']}, {t['per_first_level']:,} per class, each tilted once; "
        f"split {t['split_products']}; the curves augmented every batch as the shared network's are"
        + (f", and each of a visual hull's errors, a low roof over a flat top and a narrower base, given to "
           f"{float(t['hull']):.0%} of them (`dataset.hull_profile`; its validation and test curves too)"
           if t.get("hull") else "") + "), "
        f"{t['epochs']} epochs, batch {t['batch']}, "
        + (f"{pn['members']} networks (torch seeds {', '.join(str(m['torch_seed']) for m in t['members'])}), "
           f"each trained in {_minutes_range([m['seconds'] for m in t['members']])} on one thread; validation of each "
           f"alone {', '.join(pct(m['val']) for m in t['members'])}" if pn.get("members", 1) > 1
           else f"{t['seconds'] / 60:.1f} min")
        + (f" (its curves rendered in {t['render_seconds'] / 60:.1f} min by {t.get('workers', 1)} processes)"
           if t.get("render_seconds") is not None else "")
        + f"; validation {pct(pn['accuracy']['val'])}, "
        f"test {pct(pn['accuracy']['test'])}, temperature {pn['temperature']}.",
        "  Rendering only the front and right views of a product takes a few milliseconds (the four views and",
        "  canvases of the shared network's set take a fifth of a second), so this network sees "
        f"{t['per_first_level'] / manifest['training']['per_first_level']:g} times as",
        "  many bottles as the shared one. The shared network keeps the bottles' probability together (boxes and",
        "  tubes against bottles need the top view); among the bottle classes the two are joined as a product of",
        f"  experts, P(class) ~ P_shared(class | bottle)^w x P_profile(class), with w = {pn['weight']:g} chosen on the",
        f"  shared network's validation split (first level of its {fu.get('images', '?')} catalog images: shared network "
        f"alone {pct(fu.get('shared_alone'))}; by w {val}).",
    ]


HELDOUT_RESULT_GLOB = "heldout-*.json"  # `benchmarks/classify_heldout.py --docs`: larger held-out sets


def _interval(t: tuple | list) -> str:
    lo, hi = wilson_interval(int(t[0]), int(t[1]))
    return f"{100 * lo:.1f}-{100 * hi:.1f}%"


def _pct_interval(t: tuple | list | None) -> str:
    """A share with its 95% interval, or "-" for a figure the set has no products for."""
    return f"{_pct(t)}, {_interval(t)}" if t and t[1] else "-"


def section_signature(manifest: dict[str, Any]) -> str | None:
    """sha256 of the section cue's model (its weights, means and scales) in a manifest; None without one."""
    import hashlib

    sc = manifest.get("section")
    if not sc:
        return None
    key = json.dumps({k: sc.get(k) for k in ("kinds", "features", "weights", "mean", "scale")}, sort_keys=True)
    return hashlib.sha256(key.encode()).hexdigest()


def larger_heldout_lines(fig_dir: Path, manifest: dict[str, Any]) -> list[str]:
    """Table rows of the held-out sets `benchmarks/classify_heldout.py` measured these very models on
    (its results in ``fig_dir``, kept only where their files' checksums and the section cue's
    signature are the manifest's)."""
    files = {name: rec["sha256"] for name, rec in manifest.get("files", {}).items()}
    cue = section_signature(manifest)
    rows = []
    for f in sorted(Path(fig_dir).glob(HELDOUT_RESULT_GLOB)):
        try:
            r = json.loads(f.read_text())
            if r.get("files") != files or r.get("section") != cue:
                continue
            m = r["metrics"]
            scope = (f"families {', '.join(r['families'])} of " if r.get("families") else "")
            worn = f", {float(r['box_wear']):.0%} of the boxes worn" if r.get("box_wear") else ""
            rows.append(f"| seed {r['seed']}, {scope}{r['per_class']} per class{worn}, augmentation seed {r['aug_seed']} "
                        f"([{f.stem}.md]({Path(fig_dir).name}/{f.stem}.md)) | {_pct_interval(m['first_level_04_05'])} | "
                        f"{_pct_interval(m['code'])} | {_pct(m['catalogable'])} | {_pct(m['family'])} |")
        except (OSError, ValueError, KeyError, TypeError):
            continue  # a result of another format is not these models' figure
    return rows


def write_report(path: Path, manifest: dict[str, Any], heldout: dict[str, Any], figs: dict[str, str],
                 fig_dir_rel: str, extra: dict[str, Any] | None = None) -> None:
    """``classifier.md``: the dataset, the network, per-stage accuracy and the confusion matrices."""
    tr = manifest["training"]
    prof = manifest.get("profile")
    m = heldout["metrics"]
    lines = [
        "# The classifier cascade",
        "",
        "Generated by `station train`. Method: paper, section 3.3. The station classifies every product with a",
        "cascade of three stages on its orthographic silhouettes (views stage): (1) catalogable or not, from the",
        "silhouettes and PCA symmetry measures (mirror overlap about the vertical and principal axes, tilt of the",
        "principal axis, elongation, centroid offset); (2) macro family and first-level features; (3)",
        "second-level features, among the codes the catalog holds under the chosen first level. Products whose",
        "top and bottom silhouettes overlap a circle by at least 95%, and whose front and side silhouettes are",
        "as wide at every height (`preprocess.front_side_spread` at most 0.15: a tube whose crimp is no wider",
        "than its body has a circle for its outline from above, but its side view narrows to the crimp), take",
        "the rotational path (families 04/05 only; the model stage revolves the measured profile).",
        "Confidences are temperature-scaled softmax",
        "probabilities; below the threshold (0.8) at any stage the product goes to `needs_review` with the three",
        "most likely candidates (the candidates are ranked by P(catalogable) x P(first level) x P(second level)).",
        "",
        "## Network",
        "",
        f"- {manifest['architecture']}; {manifest['parameters']:,} parameters; input {len(manifest['views'])} x "
        f"{manifest['input']} x {manifest['input']} (views {', '.join(manifest['views'])}) plus "
        f"{manifest['n_features']} symmetry features"
        + (f" and {prof['channels']} profile curves of {prof['samples']} samples (views {', '.join(prof['views'])})"
           if prof else "") + " joined before the heads.",
        *([
            "- The profile branch is the paper's derivative analysis (section 3.4) made learnable: for the front",
            "  and right silhouettes, the width of every row from the base to the top, resampled by area to "
            f"{prof['samples']}",
            f"  heights (sub-pixel, the same at any view resolution), 1-D median filter of {prof['median']} samples, "
            "divided by the",
            "  product's largest extent, smoothed by a Gaussian of 2 samples (the steps of a pixel grid or of a",
            f"  voxel reconstruction are not slope changes); their slopes over +-{prof['slope_step']} samples and "
            "the changes of",
            "  those slopes, both as asinh(20 x value) (a taper of a few mm and a 60-degree shoulder both stay in",
            "  a range the network reads well); and each row's centre offset. A",
            "  MobileNet-style 1-D CNN (depthwise-separable convolutions, stride 2 four times, pooled by mean and max",
            "  over the height and by mean over each quarter of it)",
            "  reads them. The 64-pixel image branch alone cannot count profiles: at that size a slope change of",
            "  a few mm is under a pixel, while the curves keep it.",
        ] if prof else []),
        "- One shared backbone with one head per stage instead of one network per stage: one forward pass per",
        "  product for the whole cascade, a third of the training cost of three networks on this machine's two",
        "  cores. Separate networks per stage were not trained and compared"
        + ("; the bottles' first level has a second network of its own (below)." if manifest.get("profile_net") else "."),
        f"- Trained with plain PyTorch on CPU, one thread ({tr['epochs_run']} epochs, batch {tr['batch']}, AdamW, "
        f"warm-up and cosine decay from lr {tr['lr']}), {tr['seconds'] / 60:.1f} min; exported to ONNX "
        f"(`{manifest['model']}`, {next(iter(manifest['files'].values()))['bytes'] / 1e6:.1f} MB), run with "
        "onnxruntime.",
        f"- Temperatures (fitted on the validation split): "
        + ", ".join(f"{h} {s['temperature']}" for h, s in manifest["stages"].items()) + ".",
        *_profile_net_lines(manifest),
        *_section_lines(manifest),
        "",
        "## Training set",
        "",
        f"- Data seed {tr['data_seed']}: {tr['products']} products ({tr['per_first_level']} per first-level class, "
        f"archetypes uniform within it, 30% of families 04/05 with circular sections; {tr['negatives']} not "
        f"catalogable: blobs, jugs with handles, cans with spouts, trigger sprayers, figurines, animals, tool-like "
        f"L shapes), {tr['variants']} renderings each (tilted by up to 3 degrees at a random yaw),"
        f" {tr['images']} images.",
        f"- Split by product 70/20/10: {tr['split_products']} products; {tr['split_images']} images.",
        "- Random products are drawn with the catalog's sampling predicate (`ParamSchema.accept`, drawn again",
        "  until it holds): every feature that tells an archetype from its catalog neighbours moves the outline",
        "  by at least max(3 mm, 2% of the product's largest size): each intermediate profile of a linear",
        "  bottle against the straight line between its neighbours, of a curved bottle against the smooth curve",
        "  through the others, the taper of a 2-profile bottle; profiles at least 8% of the body height apart;",
        "  domes, cones, shoulders, rounded edges, tapered and arched lids, oval caps and bulging faces as",
        "  much. Without it a fifth to a half of the random 04/05 products had a profile within 3 mm of the",
        "  body the others make, a product of another first-level class in all but its label.",
        *([f"- {float(tr['box_wear']):.0%} of the boxes deformed like handled cartons (`training/wear.py`): each",
           "  vertical face moved with its edges by its own smooth function of height and bowed between its edges,",
           "  the top bowed or sagging, the rims rounded by up to 4 mm; the bulging cartons (0202) by up to a tenth",
           "  of their smaller side, the others (0201) within a third of the least visible feature, so that no",
           "  box takes another archetype's feature. A real carton's scan (the YCB cracker box) has one face",
           "  caved by 8 mm over a 60 mm depth: the catalog's exact boxes never showed the networks such a side."]
          if tr.get("box_wear") else []),
        "- Views are rendered like the views stage renders a perfect reconstruction (same `product_pose`, same",
        "  pixel grid; 256 pixels along the largest extent, triangles filled with OpenCV at 3x and reduced by",
        "  area, within a tenth of a pixel of the views stage's rasteriser), then standardised as in the paper's",
        "  Figure 6: black-and-white silhouettes, black padding (the product's largest extent is 1/1.3 of the",
        "  canvas, one scale for all views of a product), 1:1, resize. Online augmentation every epoch:",
        "  in-plane rotation up to 6 degrees, slight perspective (corners moved by up to 3%), noisy edges (blur,",
        "  random threshold, smooth noise, specks); profile curves scaled by up to 3% per view, their widths",
        "  rounded to a random pixel grid of 120 to 600 pixels (binary views of any resolution), with smooth",
        "  and white noise.",
        "- Not done: rendering every training product through the whole simulated rig and the reconstruction",
        "  (visual-hull artefacts are only imitated by the edge noise); it is too slow for now.",
        "",
        "## Accuracy",
        "",
        "Validation and test splits (images of the training seed's products, augmented), per head:",
        "",
        "| stage | validation | test |",
        "| --- | --- | --- |",
    ]
    for h, s in manifest["stages"].items():
        a = s["accuracy"]
        lines.append(f"| {h} | " + " | ".join("-" if a[k] is None else f"{100 * a[k]:.1f}%" for k in ("val", "test")) + " |")
    hs = manifest.get("heldout", {})
    lines += [
        "",
        f"Held-out synthetic set: data seed {hs.get('data_seed', '?')} (never used in training), "
        f"{m['products']} products, each tilted and augmented once; whole cascade (onnxruntime):",
        "",
        "| measure | result |",
        "| --- | --- |",
        f"| catalogable or not | {_pct(m['catalogable'])} |",
        f"| first level, families 04 and 05 | {_pct(m['first_level_04_05'])} |",
        f"| first level, all families | {_pct(m['first_level_all'])} |",
        f"| macro family | {_pct(m['family'])} |",
        f"| six-digit code | {_pct(m['code'])} |",
        f"| rotational path right | {_pct(m['rotational'])} |",
        f"| sent to review | {_pct(m['needs_review'])} |",
        f"| right when not sent to review | {_pct(m['right_when_not_review'])} |",
        f"| truth among the 3 candidates when sent to review | {_pct(m['truth_in_candidates_when_review'])} |",
        "",
        f"On {m['first_level_04_05'][1]} bottles one product is {100 / max(m['first_level_04_05'][1], 1):.2g} of a point: "
        "the 95% intervals (Wilson) of the first level of "
        f"families 04/05 and of the six-digit code are {_interval(m['first_level_04_05'])} and {_interval(m['code'])}. "
        "Larger held-out sets, rendered and augmented the same way from other unseen seeds, measure these models "
        "more closely (`benchmarks/classify_heldout.py`; the sets it has measured these very files on):",
        "",
    ]
    more = larger_heldout_lines(Path(path).parent / fig_dir_rel, manifest)
    if more:
        lines += ["| held-out set | first level, 04/05 (95% interval) | six-digit code (95% interval) | catalogable "
                  "| macro family |", "| --- | --- | --- | --- | --- |", *more, ""]
    else:
        lines += ["(none measured yet for these models)", ""]
    for name, f in figs.items():
        lines += [f"![{name}]({fig_dir_rel}/{f})", ""]
    lines += ["## Design measurements", "",
              "How far a random product's profiles stand out, before and after the sampling predicate: the",
              "smallest distance (mm, larger of half-width and half-depth) of a defining profile from the body the",
              "other profiles make (`catalog.families.bottles.profile_deviations`), 100 random products per class:",
              "",
              "| first level | median, no predicate | under 3 mm | under 5 mm | median, predicate | under 3 mm |",
              "| --- | --- | --- | --- | --- | --- |",
              *DEVIATION_ROWS,
              "",
              "Share of unconstrained random draws the predicate rejects, per archetype: " + DRAWS_REJECTED + ".",
              "",
              "Input options, measured on the held-out seed (first level of families 04/05, 8 classes):",
              "",
              *[f"- {t}" for t in OPTION_ROWS],
              "",
              "Rendering the training set: 0.31 s per product before on an idle core (the views stage's numpy",
              "rasteriser, and the product pose found on a 320-pixel footprint); now (OpenCV polygon fill, 160-pixel",
              "footprint, 256 instead of 160 pixels per view) 5,605 products took 8.5 min with 2 processes, 0.18 s",
              "of one process per product, under a load of about 10 on the two cores; the catalog mesh build is",
              "0.01 to 0.02 s of it.",
              ""]
    lines += ["## The station's choice: candidates verified by measurement", "",
              "The station now weighs the candidates with a choice calibrated on rig captures (a conditional logit",
              "over each candidate's probability, fit residuals, parameters out of range, features and complexity;",
              "`pipeline/measure/choice.py`, [measure-rig.md](measure-rig.md)); the hand-weighted score below is",
              "its `choice = \"weighted\"` setting, and the figures below are of it.",
              "",
              "The cascade does not decide alone. The classify stage lists its five most likely codes (and the",
              "most likely code of every macro family they leave out); the measurement stage fits each of these",
              "archetypes' models to the front, side and top silhouettes and keeps the one that fits best, weighed",
              "by the cascade's odds (`pipeline.measure.choose_candidate`): each candidate scores ln p - 20 x its",
              "front/side profile residual (mm RMS) - 3 x its top outline residual. Then, among the candidates",
              "of the best one's family and apical part whose profile residual is within 10% + 0.005 mm of its",
              "own, the one with the fewest parameters is kept: a 5-profile bottle fits a 4-profile one as",
              "well, with one profile on the line between its neighbours. A candidate whose measured",
              "parameters do not show its archetype's defining features is left out, unless none does.",
              "`benchmarks/classify_verify.py` measures it on the held-out products (the same plan and seed as",
              "the held-out set above). Each product stands upright, with the views stage's 0.2 mm/px",
              "silhouettes, not tilted or augmented, which is why the cascade's own figures differ from the",
              "table above:",
              "",
              "| families 04/05, exact views | cascade's first choice | station's choice |",
              "| --- | --- | --- |",
              *VERIFY_ROWS,
              "",
              *VERIFY_NOTES,
              ""]
    lines += ["## Latency and real scans", "",
              f"`benchmarks/classify.py --docs docs` measures the whole cascade per product and classifies the real",
              f"scans of `validation/real-scans` through the simulated rig; it writes [{fig_dir_rel}/benchmark.md]"
              f"({fig_dir_rel}/benchmark.md).", ""]
    pn = manifest.get("profile_net")
    cmd = (f"station train --out /tmp/train --per-class {tr['per_first_level']} --negatives {tr['negatives']} "
           f"--epochs {tr['epochs']}" + (f" --time-limit {tr['time_limit_s']:.0f}" if tr.get("time_limit_s") else "")
           + (f" --hull-share {float(tr.get('hull_share', 0.0)):g}"
              if float(tr.get("hull_share", 0.0)) != dataset.HULL_SHARE else "")
           + (f" --box-wear {float(tr.get('box_wear', 0.0)):g}"
              if float(tr.get("box_wear", 0.0)) != dataset.BOX_WEAR_SHARE else "")
           + ("" if prof else " --no-profiles")
           + (f" --profile-per-class {pn['training']['per_first_level']} --profile-epochs {pn['training']['epochs']}"
              + (f" --profile-members {pn['members']}" if pn.get("members", 1) > 1 else "")
              + (f" --profile-hull {float(pn['training'].get('hull', 0.0)):g}"
                 if float(pn["training"].get("hull", 0.0)) != dataset.PROFILE_HULL_SHARE else "")
              if pn else " --profile-per-class 0")
           + (f" --section-per-kind {manifest['section']['per_kind']}" if manifest.get("section")
              else " --section-per-kind 0") + " --docs docs --install")
    files = " and ".join(f"`{f}`" for f in manifest["files"])
    lines += ["## Reproducing", "",
              "    pip install -e '.[train]'      # torch 2.13 (CPU build) and onnx",
              f"    {cmd}   # the shipped run",
              "",
              "renders the data sets, trains, evaluates the exported ONNX models on the held-out set with",
              f"onnxruntime, writes this page and its plots, and copies {files} and `MANIFEST.json` into",
              "`pipeline/classify/models` (the station refuses a model whose sha256 differs from the manifest's).",
              "The run is deterministic: one seed fixes the initial weights, the batch order and every",
              "augmentation, the learning-rate schedule depends on the step count alone, and training runs on",
              "one thread with torch's deterministic kernels, so the command gives the same model files, byte",
              "for byte (the manifest's sha256), on the same software (`tests/training/test_train.py` checks it on",
              "small runs). A run folder whose `models` already hold the shared network trained with the same",
              "settings reuses it (and rendered data sets are reused too): the shipped profile network was",
              "trained so, beside the shared network of the recorded run below. Each profile network trained is",
              "kept in the run's `models/profile_member_<seed>.npz` (its weights, which the ONNX export folds, and",
              "its record): a later run on the same curves with more `--profile-members` trains only the new ones.",
              f"Recorded run: training {tr['seconds'] / 60:.1f} min"
              + (f" (limited to {tr['time_limit_s'] / 60:.0f} min of training)" if tr.get("time_limit_s") else "")
              + (f", {tr['run_seconds'] / 60:.1f} min for the whole run (data sets rendered by "
                 f"{tr.get('workers', 2)} processes in {tr['data_seconds'] / 60:.1f} min, training on one thread, "
                 "export)" if tr.get("run_seconds") and not tr.get("data_reused") else "")
              + (f"; the data sets (same seeds and sizes) were rendered by an earlier run of this command "
                 f"({tr['data_seconds'] / 60:.1f} min with {tr.get('workers', 2)} processes), so the whole command "
                 f"takes about {(tr['run_seconds'] + tr['data_seconds']) / 60:.0f} min" if tr.get("data_reused") else "")
              + " on this machine's two CPU cores, shared with other work.", "",
              "## Known limits", "",
              "- The training images are orthographic renderings of the exact meshes with imitated reconstruction",
              "  noise" + (f"; {float(tr['hull_share']):.0%} of them show their top and bottom views as the visual hull "
                          "of a random placement" if tr.get("hull_share") else
                          ", not the visual hulls of simulated captures (`--hull-share` draws a share of the top and"
                          "\n  bottom views as the visual hull of a random placement") + " on the default or ci rig "
              "shows them,",
              "  `training/hullview.py`: the ring cameras' wedges cut the outline from above, so flat sides",
              "  carry tents; the front and side views stay exact). A hull's widths differ from the exact ones by a",
              "  few per cent along a taper, at the base and over a dome, and the networks read linear bottles as",
              "  curved and profile counts wrongly from such differences: the cascade through the rig",
              "  (`benchmarks/classify_rig.py`, [classifier/rig.md](classifier/rig.md)) stays below its held-out",
              "  figures. The real-scan check goes through the rig too.",
              "- The rotational path still names a code with the CNN heads (restricted to families 04/05), so that",
              "  the operator sees one; the model stage revolves the measured profile for such products.",
              "- The not-catalogable class is only as wide as the shape generators (blobs, handles, spouts,",
              "  sprayers, figurines, animals, tools); an unseen kind of asymmetric product may pass stage 1.",
              f"- On the held-out set the cascade alone gives {_pct(m['first_level_04_05'])} for the first level of "
              f"families 04/05 (the issue's target 98.5%: {_met(m['first_level_04_05'], 0.985)})",
              f"  and {_pct(m['code'])} for the six-digit code (target 95%: {_met(m['code'], 0.95)}; the shared "
              "network alone: 85.0% and 87.2%); the larger held-out sets above, where measured, are the closer",
              "  figures. The errors left are",
              "  profile counts (most of them curved bottles, 5 taken for 4 profiles), the caps of tubes and the lids",
              "  of boxes (second levels), and fewer one-profile bottles against boxes than before the section cue",
              "  (on the held-out set of 200 per class of seed 20261220, with the shipped networks: one-profile",
              "  bottles taken for boxes, 12 of 27 first-level errors of 04/05 without the cue, 2 of 17 with it;",
              "  tubes forced into 04/05 by a circular outline from above, 35 of 200 before the front-side test,",
              "  none after). The station's",
              "  choice (above) met them on exact views of the held-out set with the shared network's candidates",
              "  alone (99.0% and 98.8%), and nearly on a fresh seed (97.5% and 97.0%): the measurement tells the",
              "  counts apart, and the cascade's job is to hold the truth among its candidates. More training",
              "  products for the shared network (1000 instead of 700 per class) did not raise its held-out first",
              "  level (85.0%, against 86.2% and 81.5% for two runs with 700 per class); more products for the",
              "  profile network did (see the input options above)."
              + (" The profile network, which decides the bottles' first level, trains on exact curves with a hull's"
                 "\n  roof and base imitated (`dataset.hull_profile`), not on curves of carved hulls." if pn and
                 pn["training"].get("hull") else
                 " Training curves from the rig's visual hulls are not built (the profile network, which decides"
                 "\n  the bottles' first level, trains on exact curves)."),
              "- A one-profile flat-top linear bottle (040101) differs from a box (020101/020102) only in its section,",
              "  and the catalog lets the two come close: a superellipse of exponent 2-5 lies a median 0.86 mm",
              "  (Hausdorff) from the nearest rectangle with rounded corners of the same width and depth, within",
              "  1 mm for 58% of random 040101 products and within the catalog's visible size (3 mm, or 2% of the",
              "  largest extent) for 96%; one pixel of the network's input is 2.7 mm there (median), and the held-out",
              "  set's imitated reconstruction noise shifts edges by about 1 mm. A rounded-edge box is within the visible size of",
              "  such a bottle for 91% of random 020102 products (`benchmarks/section_ambiguity.py`). The",
              "  sampling predicates, which make every other feature that names an archetype show by the visible",
              "  size, cannot do so here without leaving out nearly every 040101 product. The section cue reads",
              "  the difference at the views' 0.2 mm per pixel (above); it holds only for outlines as clean as the",
              "  views stage's at that scale, a coarser view (0.5 mm per pixel, say) gives it a fifth of the pixels",
              "  per millimetre it was calibrated on, and the measurement's top outline residual remains the last word.",
              "- `--time-limit` stops training at the end of the epoch in which the limit falls, before the",
              "  learning rate has decayed: the manifest marks such a model `stopped_early`, and it is not what",
              "  the command reproduces (before, the schedule followed the wall clock, and three runs of the",
              "  same data gave 83.3%, 86.2% and 81.5% on the first level of families 04/05).",
              ""]
    if extra:
        for title, body in extra.items():
            lines += [f"## {title}", "", body, ""]
    Path(path).write_text("\n".join(lines) + "\n")
