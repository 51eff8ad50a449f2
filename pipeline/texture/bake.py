"""The baker: the product's appearance from calibrated views onto a model's texture.

    result = bake_texture(mesh, pose_in_rig, views, TextureConfig(), lighting)

1. Texel -> surface (`pipeline.texture.surface`): each texel of the bake's texture on the model,
   its point and normal.
2. Every view offered to every texel (`pipeline.texture.kernel`, on each view's crop made by
   `pipeline.texture.views.prepare_view`): a view that faces the texel, sees it past the model
   itself and holds it inside the product's mask keeps its weight and its colour (shading
   divided out) among the texel's best ``max_views``.
3. A gain per view (`estimate_gains`): the median log ratio of the colours two views give the
   texels both see, fitted by least squares over the view pairs (the gains' logs sum to 0),
   divided out before fusing.
4. Fusion (`fuse`): per texel, views brighter than the (lower) median of its views by more than
   ``highlight_tolerance`` are dropped (glossy highlights), with ``photo_consistency`` those as
   much darker too (3 views or more). Two-band blending in texture space: the views left give a
   weighted mean (weights w) and a detail colour (weights w ** ``detail_power``: the best view,
   blended only where the best few weigh alike); the texture is the mean's low band (a Gaussian of
   ``blend_sigma`` texels over the seen texels) plus the detail colour's high band. No seam in
   the low frequencies where the best view changes; the detail stays one view's, sharp.
5. Texels no view sees are filled from their neighbours (`push_pull`) and flagged.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np
import trimesh
from threadpoolctl import threadpool_limits

from pipeline.texture.config import TextureConfig
from pipeline.texture.kernel import sample_view
from pipeline.texture.specular import ROUGHNESS_CANDIDATES, albedo_samples, estimate_roughness
from pipeline.texture.surface import TexelSurface, texel_surface
from pipeline.texture.views import BakeView, Lighting, decode_table, prepare_view

#: Rec. 709 luminance of linear RGB.
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])
#: Texels drawn for the gain fit (those seen by two views or more).
GAIN_TEXELS = 30000
#: Gains stay within [1 / GAIN_LIMIT, GAIN_LIMIT].
GAIN_LIMIT = 2.0
#: Pull of each view's log gain towards 0 in the fit, in view pairs' texel counts.
GAIN_PRIOR = 0.05
#: Views each face is offered to: its best by the weight at its centroid.
CANDIDATES_PER_FACE = 8
#: A face is offered to views that see its centroid up to this much below `min_cos` (its texels'
#: normals, interpolated, turn further than the face's).
CANDIDATE_COS_SLACK = 0.15
#: Depth tolerance of the visibility test growing with the depth: this fraction of it.
DEPTH_TOLERANCE_REL = 0.002
#: Samples whose colour is more than this share specular reflection are dropped.
SPECULAR_SHARE_MAX = 0.5
#: Coverage image values: seen by a view; on the model but seen by none (filled).
SEEN, UNSEEN = 255, 128


@dataclass
class Samples:
    """Each texel's best views: weights (n, K) best first (0: none), view indices, linear colours
    (n, K, 3), diffuse shading (n, K, 3; 1 without known lights) and specular reflection at each
    roughness of `ROUGHNESS_CANDIDATES` (n, K, R; 0 without)."""

    weight: np.ndarray
    view: np.ndarray
    colour: np.ndarray
    shade: np.ndarray
    spec: np.ndarray

    @classmethod
    def empty(cls, n: int, k: int) -> "Samples":
        return cls(np.zeros((n, k), np.float64), np.full((n, k), -1, np.int64), np.zeros((n, k, 3), np.float32),
                   np.ones((n, k, 3), np.float32), np.zeros((n, k, len(ROUGHNESS_CANDIDATES)), np.float32))


@dataclass
class BakeResult:
    """A baked texture and what it is made of."""

    colour: np.ndarray
    """(S, S, 3) float linear RGB at the bake's size: albedo where the lighting was divided out."""
    coverage: np.ndarray
    """(S, S) uint8: SEEN, UNSEEN (on the model, filled from neighbours) or 0 (off the model)."""
    seen_share: float
    """Share of the model's texels some view sees."""
    views_used: list[str]
    """The views that colour at least one texel."""
    texels_per_view: dict[str, int]
    gains: dict[str, float]
    roughness: float | None = None
    """The roughness the views agree best under (`pipeline.texture.specular`); None: not estimated,
    or the diffuse model alone fitted best."""
    roughness_spread: dict[str, float] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


def candidate_views(mesh: trimesh.Trimesh, pose: np.ndarray, views: Sequence[BakeView], min_cos: float) -> np.ndarray:
    """(views, faces) bool: the views each face is offered to, its CANDIDATES_PER_FACE best by the
    weight at its centroid (cosine x (focal / distance)^2; occlusion and masks left to the
    kernel), so that a texel is tried against a few views, not all of them."""
    pose = np.asarray(pose, float)
    centroid = np.asarray(mesh.triangles_center, float)
    normal = np.asarray(mesh.face_normals, float)
    score = np.zeros((len(views), len(centroid)))
    for i, v in enumerate(views):
        Rm = v.R @ pose[:3, :3]
        centre = -Rm.T @ (v.R @ pose[:3, 3] + v.t)
        d = centre - centroid
        dist = np.linalg.norm(d, axis=1)
        cos = np.einsum("fj,fj->f", normal, d) / np.maximum(dist, 1e-9)
        score[i] = np.where(cos >= min_cos - CANDIDATE_COS_SLACK, np.maximum(cos, 1e-3) * (v.K[0, 0] / dist) ** 2, 0.0)
    m = min(CANDIDATES_PER_FACE, len(views))
    threshold = -np.partition(-score, m - 1, axis=0)[m - 1] if len(views) > m else np.zeros(score.shape[1])
    return (score > 0) & (score >= threshold[None, :])


def sample_views(surf: TexelSurface, mesh: trimesh.Trimesh, pose: np.ndarray, views: Sequence[BakeView],
                 cfg: TextureConfig, lighting: Lighting | None) -> tuple[Samples, dict[str, int]]:
    """Every view offered to the texels of its candidate faces (module docstring, step 2)."""
    table = decode_table(cfg.image_transfer)
    V = np.asarray(mesh.vertices, float)
    F = np.asarray(mesh.faces, np.int64)
    P = np.ascontiguousarray(surf.points)
    N = np.ascontiguousarray(surf.normals)
    s = Samples.empty(len(P), cfg.max_views)
    offered = candidate_views(mesh, pose, views, cfg.min_cos)
    counts: dict[str, int] = {}
    none = np.zeros((0, 3))
    rough = np.asarray(ROUGHNESS_CANDIDATES, float)

    def prepare(i: int):
        texels = np.flatnonzero(offered[i][surf.faces])
        pv = prepare_view(views[i], V, F, pose, table, cfg.sharpness_weight) if len(texels) else None
        return texels, pv

    with ThreadPoolExecutor(max_workers=1) as pool:  # the next view is prepared beside the kernel
        ahead = pool.submit(prepare, 0) if views else None
        for i, view in enumerate(views):
            texels, pv = ahead.result()
            ahead = pool.submit(prepare, i + 1) if i + 1 < len(views) else None
            if pv is None:
                counts[view.name] = 0
                continue
            ldir, lrad = lighting.in_product(view.turntable_deg, pose) if lighting is not None else (none, none)
            counts[view.name] = sample_view(
                texels, P, N, pv.Rm, pv.tm, pv.K, pv.dist, pv.centre, ldir, lrad, lighting is not None, rough,
                pv.image, pv.depth, pv.edge, pv.sharp, cfg.min_cos, cfg.edge_falloff_px, cfg.depth_tolerance_mm,
                DEPTH_TOLERANCE_REL, i, s.weight, s.view, s.colour, s.shade, s.spec)
    return s, counts


def _discount_specular(s: Samples, index: int) -> None:
    """Weigh each sample by the share of its colour that is not specular reflection (at roughness
    ROUGHNESS_CANDIDATES[index]); drop those where more than SPECULAR_SHARE_MAX is (a highlight's
    place on the model is as exact as the model: there the albedo is least sure)."""
    share = s.spec[..., index] / np.maximum(s.colour @ LUMINANCE.astype(np.float32), 1e-4)
    keep = (s.weight > 0) & (share <= SPECULAR_SHARE_MAX)
    s.weight = np.where(keep, s.weight * (1.0 - np.minimum(share, SPECULAR_SHARE_MAX)), 0.0)


def _pair_medians(s: Samples, n_views: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(view a, view b, (lower) median log luminance ratio a / b, texel count) per pair of views
    that see common texels."""
    valid = s.weight > 0
    multi = np.flatnonzero(valid.sum(axis=1) >= 2)
    if len(multi) > GAIN_TEXELS:
        multi = rng.choice(multi, GAIN_TEXELS, replace=False)
    lum = np.log(np.maximum(s.colour[multi] @ LUMINANCE, 1e-4))
    v, ok = s.view[multi], valid[multi]
    keys, ratios = [], []
    k = s.weight.shape[1]
    for a in range(k):
        for b in range(a + 1, k):
            sel = ok[:, a] & ok[:, b]
            va, vb, r = v[sel, a], v[sel, b], lum[sel, a] - lum[sel, b]
            swap = va > vb
            keys.append(np.where(swap, vb, va) * n_views + np.where(swap, va, vb))
            ratios.append(np.where(swap, -r, r))
    key = np.concatenate(keys) if keys else np.zeros(0, np.int64)
    ratio = np.concatenate(ratios) if ratios else np.zeros(0)
    # one float sort orders by pair, then by ratio within a pair (ratios are logs: well inside +-50)
    composite = np.sort(key * 100.0 + np.clip(ratio, -49.0, 49.0))
    key = np.floor((composite + 50.0) / 100.0).astype(np.int64)
    ratio = composite - key * 100.0
    uniq, start, count = np.unique(key, return_index=True, return_counts=True)
    med = ratio[start + (count - 1) // 2]  # each pair's lower median
    return uniq // n_views, uniq % n_views, med, count


def estimate_gains(s: Samples, n_views: int, seed: int = 0) -> np.ndarray:
    """(views,) gain of each view (module docstring, step 3); 1 for views that share no texel."""
    a, b, med, count = _pair_medians(s, n_views, np.random.default_rng(seed))
    if len(a) == 0:
        return np.ones(n_views)
    w = np.sqrt(count.astype(float))
    A = np.zeros((len(a) + n_views + 1, n_views))
    rhs = np.zeros(len(A))
    rows = np.arange(len(a))
    A[rows, a] = w
    A[rows, b] = -w
    rhs[: len(a)] = w * med
    prior = np.sqrt(GAIN_PRIOR * max(float(np.median(count)), 1.0))
    A[len(a) + np.arange(n_views), np.arange(n_views)] = prior
    A[-1] = 1.0  # the logs sum to 0
    g = np.linalg.lstsq(A, rhs, rcond=None)[0]
    return np.exp(np.clip(g, -np.log(GAIN_LIMIT), np.log(GAIN_LIMIT)))


def _lower_median(lum: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(n,) the lower median of each row's valid entries (one of them; NaN where none is)."""
    x = np.sort(np.where(valid, lum, np.inf), axis=1)
    cnt = valid.sum(axis=1)
    ref = np.take_along_axis(x, np.maximum((cnt - 1) // 2, 0)[:, None], axis=1)[:, 0]
    return np.where(cnt > 0, ref, np.nan)


def fuse(s: Samples, gains: np.ndarray, cfg: TextureConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """((n, 3) weighted mean colour, (n, 3) detail colour, (n,) seen) of every texel, linear
    (module docstring, step 4)."""
    colour = s.colour / gains[np.maximum(s.view, 0)][..., None]
    valid = s.weight > 0
    lum = colour @ LUMINANCE
    med = _lower_median(lum, valid)[:, None]
    tau = cfg.highlight_tolerance
    with np.errstate(invalid="ignore"):
        keep = valid & ~(lum > med * (1 + tau))
        if cfg.photo_consistency:
            keep &= ~((valid.sum(axis=1) >= 3)[:, None] & (lum < med * (1 - tau)))
    w = np.where(keep, s.weight, 0.0)
    seen = w.sum(axis=1) > 0
    mean = np.zeros((len(w), 3))
    detail = np.zeros((len(w), 3))
    ws = w[seen] / w[seen].max(axis=1, keepdims=True)
    mean[seen] = np.einsum("nk,nkc->nc", ws, colour[seen]) / ws.sum(axis=1, keepdims=True)
    wp = ws ** cfg.detail_power
    detail[seen] = np.einsum("nk,nkc->nc", wp, colour[seen]) / wp.sum(axis=1, keepdims=True)
    return mean, detail, seen


def _low(image: np.ndarray, known: np.ndarray, sigma: float) -> np.ndarray:
    """The Gaussian blur of ``image`` over its ``known`` texels alone."""
    k = known.astype(np.float32)
    num = cv2.GaussianBlur(image * k[..., None], (0, 0), sigma)
    den = cv2.GaussianBlur(k, (0, 0), sigma)
    return num / np.maximum(den, 1e-6)[..., None]


def two_band(surf: TexelSurface, mean: np.ndarray, detail: np.ndarray, seen: np.ndarray,
             sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """((S, S, 3) texture of the seen texels: the mean's low band + the detail's high band, (S, S) seen)."""
    size = surf.size
    known = np.zeros((size, size), bool)
    known[surf.rows[seen], surf.cols[seen]] = True
    M = np.zeros((size, size, 3), np.float32)
    D = np.zeros((size, size, 3), np.float32)
    M[surf.rows, surf.cols] = mean
    D[surf.rows, surf.cols] = detail
    return _low(M, known, sigma) + D - _low(D, known, sigma), known


def push_pull(image: np.ndarray, known: np.ndarray) -> np.ndarray:
    """``image`` (S, S, C) with its unknown texels filled from the known ones around them: the
    known texels' average down a pyramid, then back up where a level knows nothing."""
    w = known.astype(np.float32)
    c = image.astype(np.float32) * w[..., None]
    levels = [(c, w)]
    while min(c.shape[:2]) > 1:
        h, wd = (c.shape[0] + 1) // 2, (c.shape[1] + 1) // 2
        c = cv2.resize(c, (wd, h), interpolation=cv2.INTER_AREA)
        w = cv2.resize(w, (wd, h), interpolation=cv2.INTER_AREA)
        levels.append((c, w))
    c, w = levels[-1]
    out = c / np.maximum(w, 1e-12)[..., None]
    for c, w in reversed(levels[:-1]):
        up = cv2.resize(out, (c.shape[1], c.shape[0]), interpolation=cv2.INTER_LINEAR)
        out = np.where(w[..., None] > 0, c / np.maximum(w, 1e-12)[..., None], up)
    return out


def bake_texture(mesh: trimesh.Trimesh, pose: np.ndarray, views: Sequence[BakeView], cfg: TextureConfig | None = None,
                 lighting: Lighting | None = None) -> BakeResult:
    """Bake ``views`` onto ``mesh`` (product frame, mm, with ``visual.uv``) placed in the rig by
    ``pose`` (4 x 4, product to rig); ``lighting`` divides out the known lights' diffuse shading
    (None: the colours as the views give them, gains divided out)."""
    # small products of arrays with 3-vectors and a least-squares fit of a few hundred rows:
    # more BLAS threads than one only spin (ten times the CPU time of the gain fit)
    with threadpool_limits(1, user_api="blas"):
        return _bake(mesh, pose, views, cfg or TextureConfig(), lighting)


def _bake(mesh: trimesh.Trimesh, pose: np.ndarray, views: Sequence[BakeView], cfg: TextureConfig,
          lighting: Lighting | None) -> BakeResult:
    """`bake_texture`'s steps (module docstring)."""
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    surf = texel_surface(mesh, cfg.bake_size)
    times["surface"] = time.perf_counter() - t0
    samples, counts = sample_views(surf, mesh, pose, views, cfg, lighting)
    times["sample"] = time.perf_counter() - t0 - times["surface"]
    t1 = time.perf_counter()
    index, spread = (estimate_roughness(samples.weight, samples.colour, samples.shade, samples.spec)
                     if lighting is not None and cfg.specular else (None, {}))
    if index is not None:
        _discount_specular(samples, index)
    samples.colour = albedo_samples(samples.colour, samples.shade, samples.spec, index)
    fit = cfg.gain_correction and cfg.shading != "none" and len(views) > 1
    gains = estimate_gains(samples, len(views)) if fit else np.ones(len(views))
    mean, detail, seen = fuse(samples, gains, cfg)
    image, known = two_band(surf, mean, detail, seen, cfg.blend_sigma)
    filled = np.clip(push_pull(image, known), 0.0, 1.0)
    coverage = np.zeros((cfg.bake_size, cfg.bake_size), np.uint8)
    coverage[surf.rows, surf.cols] = np.where(seen, SEEN, UNSEEN)
    times["fuse"] = time.perf_counter() - t1
    used = sorted({views[int(v)].name for v in np.unique(samples.view[samples.weight > 0])})
    return BakeResult(filled, coverage, float(seen.mean()), used, counts,
                      {v.name: round(float(g), 4) for v, g in zip(views, gains)},
                      None if index is None else ROUGHNESS_CANDIDATES[index], spread,
                      {k: round(v, 4) for k, v in times.items()})
