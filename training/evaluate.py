"""Evaluation of a trained cascade (onnxruntime) on a held-out synthetic set, the shares it
reports with their confidence intervals, and confusion matrices (plots like the paper's Figure 7).
The report ``classifier.md`` is written by `training.report`."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.classify import labels, preprocess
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


CONFUSIONS = ("catalogable", "first_level_04_05", "first_level", "code")
"""The confusion matrices `write_confusions` plots, in the report's order."""


def confusion_files() -> dict[str, str]:
    """The file name of each confusion plot (`CONFUSIONS`) in the report's plot folder."""
    return {name: f"confusion_{name}.png" for name in CONFUSIONS}


def write_confusions(rows: list[dict[str, Any]], out_dir: Path) -> dict[str, str]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fl = list(labels.first_levels())
    fl45 = [c for c in fl if c[:2] in ("04", "05")]
    files = confusion_files()
    figs = {}
    specs = [("catalogable", "catalogable", ["catalogable", NOT_CAT], "stage 1: catalogable or not"),
             ("first_level_04_05", "first_level", fl45,
              "stage 2: first-level features of families 04 and 05 (cf. paper Fig. 7)"),
             ("first_level", "first_level", fl + [NOT_CAT], "stage 2: family and first level (whole cascade)"),
             ("code", "code", list(labels.all_codes()) + [NOT_CAT], "whole cascade: six-digit code")]
    for name, key, classes, title in specs:
        M = confusion([r for r in rows if key != "first_level" or name != "first_level_04_05"
                       or (r["truth"] or "")[:2] in ("04", "05")], key, classes)
        f = out_dir / files[name]
        plot_confusion(M, classes, title, f)
        figs[name] = f.name
    return figs
