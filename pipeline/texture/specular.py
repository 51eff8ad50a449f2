"""The product's roughness from the views themselves, and the lights' specular reflection taken
out of the colours.

Where the lights are known, each view's colour at a texel is ``albedo * diffuse + specular``
(`pipeline.texture.kernel`: glTF's metallic-roughness model of a dielectric, F0 0.04), the
specular reflection known for any roughness. The roughness is the one of `ROUGHNESS_CANDIDATES`
(or none: the diffuse model alone) under which the views agree best on the texels' albedo: the
median over texels seen by 3 views or more of the weighted mean absolute deviation of their
albedo's luminance, relative to its mean. Too smooth a surface predicts sharp highlights the
views do not show (the albedo falls, or turns negative, where they were predicted); too rough a
one leaves the sheen the views do show.
"""
from __future__ import annotations

import numpy as np

#: Roughness values tried (glTF's perceptual roughness).
ROUGHNESS_CANDIDATES = (0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0)
#: Texels (seen by 3 views or more) the roughness is chosen on.
ROUGHNESS_TEXELS = 20000
#: Rec. 709 luminance of linear RGB.
_LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


def albedo_samples(colour: np.ndarray, shade: np.ndarray, spec: np.ndarray, index: int | None) -> np.ndarray:
    """(n, K, 3) albedo of each sample: its colour less the specular reflection at roughness
    ``ROUGHNESS_CANDIDATES[index]`` (none: ``index`` None), over the diffuse shading, at least 0."""
    c = colour if index is None else colour - spec[..., index][..., None]
    return np.maximum(c / np.maximum(shade, 1e-6), 0.0)


def _spread(lum: np.ndarray, w: np.ndarray) -> float:
    """Median over rows of the weighted mean absolute deviation of ``lum`` relative to its mean."""
    total = w.sum(axis=1)
    mean = (w * lum).sum(axis=1) / total
    dev = (w * np.abs(lum - mean[:, None])).sum(axis=1) / total
    return float(np.median(dev / np.maximum(np.abs(mean), 0.02)))


def estimate_roughness(weight: np.ndarray, colour: np.ndarray, shade: np.ndarray, spec: np.ndarray,
                       seed: int = 0) -> tuple[int | None, dict[str, float]]:
    """(the index into ROUGHNESS_CANDIDATES the views agree best under, or None for the diffuse
    model alone; the spread of every candidate, ``"none"`` included)."""
    valid = weight > 0
    multi = np.flatnonzero(valid.sum(axis=1) >= 3)
    if len(multi) == 0:
        return None, {}
    if len(multi) > ROUGHNESS_TEXELS:
        multi = np.random.default_rng(seed).choice(multi, ROUGHNESS_TEXELS, replace=False)
    w = np.where(valid[multi], weight[multi], 0.0)
    c, s, p = colour[multi], shade[multi], spec[multi]
    scores = {"none": _spread(albedo_samples(c, s, p, None) @ _LUMINANCE, w)}
    for j, r in enumerate(ROUGHNESS_CANDIDATES):
        scores[f"{r:g}"] = _spread(albedo_samples(c, s, p, j) @ _LUMINANCE, w)
    best = min(scores, key=scores.get)
    index = None if best == "none" else ROUGHNESS_CANDIDATES.index(float(best))
    return index, {k: round(v, 5) for k, v in scores.items()}
