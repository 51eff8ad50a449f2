"""The section cue's calibration (`station train`): the multinomial logistic model that the
runtime's `pipeline.classify.section.SectionCue` applies (the manifest's ``section`` record),
fitted on the cue features (`section.features`) of products of its own data seed, each leaning
once as the training set leans it, their top outlines roughened as a rougher reconstruction's
would be (`augment`; the held-out evaluation roughens them too).
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np

from pipeline.classify import section
from pipeline.classify.section import FEATURES, KINDS
from training import dataset

NOISE_PX = 1.0    # RMS (pixels, 0.2 mm) of the outline error `augment` imitates at most

_TH = np.linspace(0.0, 2 * np.pi, section.DIRECTIONS, endpoint=False)  # the support function's directions


def augment(h: np.ndarray, rng: np.random.Generator, noise_px: float = NOISE_PX, white_px: float = 0.15) -> np.ndarray:
    """A support function as a rougher top outline would give it (a visual hull's, say): a smooth
    periodic error of harmonics 2 to 12 (falling as 1/k) with an RMS of up to `noise_px` pixels,
    plus white noise of `white_px`."""
    k = np.arange(2, 13)
    coef = rng.normal(0.0, 1.0, (2, len(k))) / k
    err = coef[0] @ np.cos(np.outer(k, _TH)) + coef[1] @ np.sin(np.outer(k, _TH))
    err *= rng.uniform(0.0, noise_px) / max(float(np.sqrt(np.mean(err ** 2))), 1e-12)
    return (np.asarray(h, np.float64) + err + rng.normal(0.0, white_px, len(_TH))).astype(np.float32)


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1e-3) -> dict[str, Any]:
    """Multinomial logistic regression (L-BFGS on the mean cross-entropy plus `l2` on the weights)
    of kinds `y` (indices into KINDS) on features `X` (n, 3); returns the manifest record."""
    from scipy.optimize import minimize

    X = np.asarray(X, np.float64)
    y = np.asarray(y, int)
    mean, scale = X.mean(axis=0), X.std(axis=0) + 1e-9
    Z = np.hstack([(X - mean) / scale, np.ones((len(X), 1))])
    k = len(KINDS)
    Y = np.eye(k)[y]

    def loss(flat: np.ndarray) -> tuple[float, np.ndarray]:
        W = flat.reshape(k, -1)
        lg = Z @ W.T
        lg = lg - lg.max(axis=1, keepdims=True)
        P = np.exp(lg)
        P /= P.sum(axis=1, keepdims=True)
        ce = -np.mean(np.log(np.clip((P * Y).sum(axis=1), 1e-300, None)))
        g = (P - Y).T @ Z / len(Z)
        g[:, :-1] += 2 * l2 * W[:, :-1]
        return ce + l2 * float(np.sum(W[:, :-1] ** 2)), g.ravel()

    res = minimize(loss, np.zeros(k * Z.shape[1]), jac=True, method="L-BFGS-B")
    W = res.x.reshape(k, -1)
    pred = np.argmax(Z @ W.T, axis=1)
    return {"kinds": list(KINDS), "features": list(FEATURES), "weights": W.round(6).tolist(),
            "mean": mean.round(6).tolist(), "scale": scale.round(6).tolist(),
            "accuracy": round(float(np.mean(pred == y)), 4), "cross_entropy": round(float(res.fun), 4)}


def _section_features(args: tuple[dataset.ProductSpec, float]) -> np.ndarray:
    spec, hull_share = args
    rng = np.random.default_rng(spec.seed + 1)
    m = dataset.posed(dataset.tilt(dataset.build_mesh(spec), rng, 3.0))
    return section.features(augment(dataset.top_support(m, dataset.hull_outline(spec, m, 0, hull_share)), rng))


def section_features_all(specs: list[dataset.ProductSpec], workers: int = 1, log=print,
                         hull_share: float = 0.0) -> list[np.ndarray]:
    """The section cue's features (`section.features`) of each product, tilted once as
    `dataset.render_product` tilts it, a share `hull_share` of them seen as the visual hull shows
    them (`dataset.hull_outline`), its outline roughened once (`augment`)."""
    return dataset._render_all(_section_features, [(s, hull_share) for s in specs], workers, log, chunksize=4,
                               every=200, what="section features of {} products")


def calibrate(seed: int, per_kind: int, workers: int = 2, log: Callable[[str], None] = print,
              hull_share: float = 0.0) -> dict[str, Any]:
    """Render `per_kind` random products of each kind (superellipse: 040101-040103, rounded:
    020102, sharp: 020101/020103/020104), leaning as `dataset.generate` leans them, take their
    cue features from the views-scale top silhouette and fit the logistic model."""
    codes = {"superellipse": ("040101", "040102", "040103"), "rounded": ("020102",),
             "sharp": ("020101", "020103", "020104")}
    rng = np.random.default_rng(seed)
    items = []
    for k, kind in enumerate(KINDS):
        for i in range(per_kind):
            code = codes[kind][i % len(codes[kind])]
            items.append((dataset.ProductSpec(len(items), code, "catalog", int(rng.integers(2**31))), k))
    feats = section_features_all([s for s, _ in items], workers=workers, log=log, hull_share=hull_share)
    X = np.stack(feats)
    y = np.array([k for _, k in items])
    rec = fit_logistic(X, y)
    rec.update({"data_seed": int(seed), "per_kind": int(per_kind), "codes": {k: list(v) for k, v in codes.items()}})
    if hull_share:
        rec["hull_share"] = float(hull_share)
    return rec
