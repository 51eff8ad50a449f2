"""The synthetic training set: orthographic silhouettes of catalog products at random
in-range parameters and of not-catalogable shapes, with the augmentations of the paper
(black-and-white silhouettes, black padding so a random rotation cuts nothing, 1:1, resize)
and those a real station meets (small tilts of the product on the plate, slight
perspective, noisy reconstruction edges).

Views are rendered as the views stage renders a perfect reconstruction: the product is
placed by the same `product_pose` (footprint principal axes, long axis along X; the surface's
where the footprint has none) and drawn on
the same orthographic pixel grid (with OpenCV's polygon fill, `fill_silhouette`; the profile
curves of the second input branch come from the covered share of each pixel). Random
products follow the catalog's sampling predicate (their distinguishing features visible).
Products are split 70/20/10 into train / validation / test by product (all the images of
one product fall in one split).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
import trimesh
from trimesh.transformations import rotation_matrix

from pipeline.classify import labels, preprocess, section
from training import hullview, shapes

RENDER_PX = 256  # pixels along the product's largest extent when rendering
# share of the training images whose top and bottom views are the visual hull's (`hullview`); 0.5 was
# measured no better through the rig than 0 (docs/classifier.md), so the default keeps the exact views
HULL_SHARE = 0.0
# share of the training set's boxes deformed like handled cartons (`wear.worn_box`; `station train
# --box-wear`, the shipped run's): on worn held-out boxes the macro family went from 79% to 98%
BOX_WEAR_SHARE = 0.5
SPLITS = ("train", "val", "test")
SPLIT_FRACTIONS = (0.7, 0.2, 0.1)
ROTATIONAL_SHARE = 0.3  # share of family 04/05 products built with circular sections


@dataclass
class ProductSpec:
    """One synthetic product: a catalog code (or None for not catalogable) and how to build it."""

    index: int
    code: str | None
    kind: str
    """'catalog', 'rotational' or a negative shape kind."""
    seed: int


def plan(seed: int, per_first_level: int, negatives: int) -> list[ProductSpec]:
    """Products to generate: `per_first_level` per first-level class (archetypes drawn
    uniformly inside it, families 04/05 partly rotational) and `negatives` not catalogable."""
    import catalog

    rng = np.random.default_rng(seed)
    by_fl: dict[str, list[str]] = {}
    for c in labels.all_codes():
        by_fl.setdefault(c[:4], []).append(c)
    specs: list[ProductSpec] = []
    for fl in sorted(by_fl):
        codes = by_fl[fl]
        for k in range(per_first_level):
            code = codes[k % len(codes)]
            rot = catalog.get(code).can_rotate and rng.random() < ROTATIONAL_SHARE
            specs.append(ProductSpec(len(specs), code, "rotational" if rot else "catalog", int(rng.integers(2**31))))
    for k in range(negatives):
        specs.append(ProductSpec(len(specs), None, shapes.KINDS[k % len(shapes.KINDS)], int(rng.integers(2**31))))
    return specs


def split_of(specs: list[ProductSpec], seed: int) -> dict[int, str]:
    """70/20/10 by product, stratified by first-level class (or not catalogable)."""
    rng = np.random.default_rng(seed + 7919)
    groups: dict[str, list[int]] = {}
    for s in specs:
        groups.setdefault(s.code[:4] if s.code else "neg", []).append(s.index)
    out: dict[int, str] = {}
    for g in sorted(groups):
        idx = np.array(groups[g])
        rng.shuffle(idx)
        n = len(idx)
        n_tr = int(round(n * SPLIT_FRACTIONS[0]))
        n_va = int(round(n * SPLIT_FRACTIONS[1]))
        for j, i in enumerate(idx):
            out[int(i)] = "train" if j < n_tr else "val" if j < n_tr + n_va else "test"
    return out


def build_mesh(spec: ProductSpec, box_wear: float = 0.0) -> trimesh.Trimesh:
    """The product's mesh (plate frame); a box (family 02) with probability `box_wear` deformed
    like a handled carton (`wear.worn_box`: in full for the bulging cartons of 0202, within a third
    of the least visible feature for 0201). The wear draws from its own stream: every other draw
    stays that of a set without it."""
    rng = np.random.default_rng(spec.seed)
    if spec.code is None:
        return shapes.negative(rng, spec.kind)[1]
    import catalog

    a = catalog.get(spec.code)
    rot = spec.kind == "rotational"
    mesh = a.build(a.sample(rng, rotational=rot), rotational=rot).mesh
    if box_wear > 0 and spec.code[:2] == "02":
        wrng = np.random.default_rng([spec.seed, 17])
        if wrng.random() < box_wear:
            from training.wear import worn_box

            mesh = worn_box(mesh, wrng, strong=spec.code[:4] == "0202")
    return mesh


def tilt(mesh: trimesh.Trimesh, rng: np.random.Generator, max_deg: float) -> trimesh.Trimesh:
    """The mesh leaning by up to `max_deg` degrees (a product not quite upright), back on z = 0."""
    m = mesh.copy()
    ang = np.radians(rng.uniform(0, max_deg))
    az = rng.uniform(0, 2 * np.pi)
    m.apply_transform(rotation_matrix(ang, [np.cos(az), np.sin(az), 0]))
    m.apply_transform(rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 0, 1]))  # any yaw on the plate
    m.apply_translation([0, 0, -m.bounds[0, 2]])
    return m


SUPERSAMPLE = 3  # silhouettes are filled at this many pixels per pixel, then reduced by area
FILL_THRESHOLD = 0.6  # covered share of a pixel from which it is in the silhouette
POSE_FOOTPRINT_MM = 40.0  # footprint size at which the product pose is found (scale-free but for the origin)


def fill_silhouette(mesh: trimesh.Trimesh, name: str, mm_per_px: float, margin_mm: float,
                    coverage: bool = False, hull: "hullview.HullOutline | None" = None) -> np.ndarray:
    """(h, w) bool orthographic silhouette of view `name` on the pixel grid of
    `pipeline.views.render_ortho` (pixel centres inside a projected triangle), drawn with
    OpenCV's polygon fill: triangles filled at `SUPERSAMPLE` x the resolution, reduced by
    area and thresholded at `FILL_THRESHOLD` (above one half: a fill covers every sub-pixel
    its edges touch). About ten times faster than the depth-buffer rasteriser and within a
    tenth of a pixel of it along the outline (measured: 30-40 pixels differ along an outline
    of 870). With `coverage`, the (h, w) float32 covered share of every pixel instead.

    With `hull` (`hullview.outline`) the top and bottom views are drawn as the visual hull shows
    them: the silhouette, and the hull's polygon where the top camera's grown view of the
    silhouette covers it (the grid grows to hold the polygon)."""
    from pipeline.views import VIEW_AXES

    look, right, down = (np.asarray(a, float) for a in VIEW_AXES[name])
    V = np.asarray(mesh.vertices, float)
    u, v = V @ right, V @ down
    if hull is not None and name not in ("top", "bottom"):
        hull = None
    uu, vv = u, v
    if hull is not None:
        P3 = np.c_[hull.polygon, np.zeros(len(hull.polygon))]
        uu, vv = np.r_[u, P3 @ right], np.r_[v, P3 @ down]
    u0 = np.floor((uu.min() - margin_mm) / mm_per_px) * mm_per_px
    v0 = np.floor((vv.min() - margin_mm) / mm_per_px) * mm_per_px
    w = int(np.ceil((uu.max() + margin_mm - u0) / mm_per_px)) + 1
    h = int(np.ceil((vv.max() + margin_mm - v0) / mm_per_px)) + 1
    K, shift = SUPERSAMPLE, 4

    def to_px(pu: np.ndarray, pv: np.ndarray) -> np.ndarray:
        return np.stack([(pu - u0) / mm_per_px, (pv - v0) / mm_per_px], 1) * K + (K - 1) / 2

    xy = to_px(u, v)
    # the faces that face the viewer cover a closed mesh's silhouette; faces seen edge-on
    # would only add slivers that fatten the outline
    faces = np.asarray(mesh.faces)
    facing = faces[np.asarray(mesh.face_normals) @ look < -1e-6]
    tri = np.round(xy * (1 << shift)).astype(np.int32)[facing if len(facing) else faces]
    img = np.zeros((h * K, w * K), np.uint8)
    for t in tri:
        cv2.fillConvexPoly(img, t, 1, lineType=cv2.LINE_8, shift=shift)
    if hull is not None:
        poly = np.zeros_like(img)
        cv2.fillConvexPoly(poly, np.round(to_px(P3 @ right, P3 @ down) * (1 << shift)).astype(np.int32), 1,
                           lineType=cv2.LINE_8, shift=shift)
        if hull.top_xy is not None:  # the top camera's view, grown over the product's height
            t3 = np.array([[hull.top_xy[0], hull.top_xy[1], 0.0]])
            c = to_px(t3 @ right, t3 @ down)[0]
            g = hull.grow
            A = np.array([[g, 0, (1 - g) * c[0]], [0, g, (1 - g) * c[1]]], np.float32)
            seen = cv2.warpAffine(img, A, (img.shape[1], img.shape[0]), flags=cv2.INTER_NEAREST) | img
            poly &= seen
        img |= poly
    cov = cv2.resize(img.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    return cov if coverage else cov >= FILL_THRESHOLD


def render_silhouettes(mesh: trimesh.Trimesh, names: Iterable[str] = ("front", "right", "top", "bottom"),
                       px: int = RENDER_PX, coverage: bool = False, mm_per_px: float | None = None) -> dict[str, np.ndarray]:
    """Orthographic silhouettes of a plate-frame mesh as the views stage makes them (same
    product frame, same pixel grid; drawn by `fill_silhouette`), `px` pixels along the largest
    extent or, given, at `mm_per_px` (the section cue reads the top view at the views' scale);
    with `coverage`, the covered share of every pixel (float) instead."""
    return render_posed(posed(mesh), names, px, coverage, mm_per_px)


def render_posed(m: trimesh.Trimesh, names: Iterable[str] = ("front", "right", "top", "bottom"),
                 px: int = RENDER_PX, coverage: bool = False, mm_per_px: float | None = None,
                 hull: hullview.HullOutline | None = None) -> dict[str, np.ndarray]:
    """`render_silhouettes` of a mesh already in its product frame (`posed`); with `hull`, its
    top and bottom views as the visual hull shows them (`fill_silhouette`)."""
    if mm_per_px is None:
        mm_per_px = float(max(m.extents)) / px
    return {n: fill_silhouette(m, n, mm_per_px, 2 * mm_per_px, coverage, hull) for n in names}


def posed(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """A plate-frame mesh moved into its product frame (`product_pose`)."""
    from pipeline.views.orient import product_pose

    # the pose is scale-free but for the origin: find it on a mesh scaled to a small
    # footprint (the footprint raster is the costly part), then scale the origin back
    k = POSE_FOOTPRINT_MM / max(float(max(mesh.extents[:2])), 1e-6)
    small = mesh.copy()
    small.apply_scale(k)
    pose = product_pose(small)
    pose[:3, 3] /= k
    m = mesh.copy()
    m.apply_transform(np.linalg.inv(pose))
    return m


def top_support(mesh_product: trimesh.Trimesh, hull: hullview.HullOutline | None = None) -> np.ndarray:
    """The section cue's support function (`section.support_function`, pixels) of a product-frame
    mesh's top silhouette at the views stage's scale, as that stage draws it (bool); with `hull`,
    of the visual hull's top view."""
    return section.support_function(fill_silhouette(mesh_product, "top", section.MM_PER_PX, 2 * section.MM_PER_PX,
                                                    hull=hull))


def hull_outline(spec: ProductSpec, m: trimesh.Trimesh, variant: int, share: float) -> hullview.HullOutline | None:
    """With probability `share`, the visual hull's outline from above of product-frame mesh `m`
    (rendering `variant` of `spec`) on a random rig preset and placement; None otherwise. Its own
    random stream: the tilts and every other draw stay those of a set without hulls."""
    if share <= 0:
        return None
    rng = np.random.default_rng([spec.seed, 11, variant])
    if rng.random() >= share:
        return None
    return hullview.outline(m.vertices, *hullview.placement(rng))


def render_product(spec: ProductSpec, variants: int, max_tilt_deg: float = 3.0, upright_first: bool = True,
                   support: bool = False, hull_share: float = 0.0, box_wear: float = 0.0) -> list[dict]:
    """`variants` renderings (the first upright unless not `upright_first`, the others tilted)
    as canvases + features; with `support`, the section cue's support function of each too
    (`top_support`); a share `hull_share` of them with the top and bottom views of the visual
    hull (`hull_outline`); a box worn with probability `box_wear` (`build_mesh`)."""
    mesh = build_mesh(spec, box_wear)
    rng = np.random.default_rng(spec.seed + 1)
    out = []
    for v in range(variants):
        m = posed(mesh if (v == 0 and upright_first) else tilt(mesh, rng, max_tilt_deg))
        ho = hull_outline(spec, m, v, hull_share)
        cov = render_posed(m, coverage=True, hull=ho)
        cans, feats = preprocess.product_inputs({n: c >= FILL_THRESHOLD for n, c in cov.items()})
        # profile curves from the covered shares: sub-pixel widths, as the views stage's 0.2 mm/px
        # silhouettes give them
        r = {"canvases": cans, "features": feats, "profiles": preprocess.profile_curves(cov)}
        if support:
            r["support"] = top_support(m, ho)
        out.append(r)
    return out


# ---- 2-D augmentation (online, per epoch) -------------------------------------------

def augment(canvas: np.ndarray, rng: np.random.Generator, rot_deg: float = 6.0, persp: float = 0.03,
            edge_px: float = 1.5) -> np.ndarray:
    """Random in-plane rotation and slight perspective (the black padding keeps the shape
    whole), then noisy edges (erode/dilate and a smooth random boundary), on a uint8 canvas."""
    n = canvas.shape[0]
    src = np.float32([[0, 0], [n, 0], [n, n], [0, n]])
    dst = src + rng.uniform(-persp, persp, size=(4, 2)).astype(np.float32) * n
    c = n / 2
    a = np.radians(rng.uniform(-rot_deg, rot_deg))
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]], np.float32)
    dst = (dst - c) @ R.T + c
    H = cv2.getPerspectiveTransform(src, dst.astype(np.float32))
    img = cv2.warpPerspective(canvas.astype(np.float32) / 255.0, H, (n, n), flags=cv2.INTER_LINEAR, borderValue=0)
    # noisy edges: blur, add a smooth noise field, threshold
    noise = cv2.resize(rng.normal(0, 1, (n // 8, n // 8)).astype(np.float32), (n, n), interpolation=cv2.INTER_CUBIC)
    sig = max(0.5, edge_px)
    img = cv2.GaussianBlur(img, (0, 0), sig)
    thr = 0.5 + rng.uniform(-0.15, 0.15) + 0.12 * noise * rng.uniform(0, 1)
    out = (img > thr).astype(np.uint8) * 255
    if rng.random() < 0.2:  # specks of reconstruction noise
        k = int(rng.integers(1, 4))
        for _ in range(k):
            y, x = rng.integers(0, n, 2)
            cv2.circle(out, (int(x), int(y)), int(rng.integers(1, 3)), 255 if rng.random() < 0.5 else 0, -1)
    return out


PROFILE_HULL_SHARE = 0.5
"""Probability of each of `hull_profile`'s two effects on a training curve of the profile network
(`station train --profile-hull`). Five networks so trained against five on exact curves, through the
default rig: the first level of families 04/05 147/160 against 142/160 (data seeds 91-93), the same
on exact views within noise (docs/classifier.md, "Through the rig")."""
HULL_ROOF = 0.25   # largest roof height, in units of the top's smaller half width
HULL_BASE = 0.015  # largest narrowing of the base's lowest samples, relative


def hull_profile(prof: np.ndarray, rng: np.random.Generator, share: float = PROFILE_HULL_SHARE) -> np.ndarray:
    """Profile curves (`preprocess.profile_curves`) as a visual hull gives them (`hullview` is the
    top view's counterpart): with probability `share`, a low hip roof over the top (no camera lies
    in a flat top's plane: height up to HULL_ROOF of the top's smaller half width, narrowing to a
    ridge, the curves rescaled as the product grows taller; only for products whose height is their
    largest extent); with probability `share`, the lowest 1-3 samples up to HULL_BASE narrower
    (where the product meets the plate). Slopes are left for `augment_profiles` to recompute."""
    p = np.array(prof, np.float32, copy=True)
    nv = len(preprocess.PROFILE_VIEWS)
    n = p.shape[1]
    W, C = p[:nv], p[3 * nv:4 * nv]
    top = W[:, -6:-2].mean(axis=1)
    if rng.random() < share and W.max() < 0.999 and top.min() > 0.02:
        r = rng.uniform(0.0, HULL_ROOF) * top.min() / 2  # the roof's height, the product's height being 1
        grid = np.linspace(0, 1, n)
        u = grid * (1 + r)  # the samples' heights on the taller product, in units of the old height
        up = np.clip((u - 1) / max(r, 1e-6), 0, 1)  # how far up the roof
        inside = np.minimum(u, 1)
        drop = 0.9 * top.min()
        W2 = [np.where(u > 1, top[v] - up * drop, np.interp(inside, grid, W[v])) / (1 + r) for v in range(nv)]
        C2 = [np.interp(inside, grid, C[v]) / (1 + r) for v in range(nv)]
        p[:nv] = np.maximum(np.array(W2), 0)
        p[3 * nv:4 * nv] = np.array(C2)
    if rng.random() < share:
        k = int(rng.integers(1, 4))
        p[:nv, :k] *= 1 - rng.uniform(0, HULL_BASE)
    return p


def augment_profiles(prof: np.ndarray, rng: np.random.Generator, scale: float = 0.03, smooth: float = 0.004,
                     white: float = 0.0008, hull: float = 0.0) -> np.ndarray:
    """Profile curves (`preprocess.profile_curves`) as a rougher reconstruction would give them:
    each view's widths scaled by up to `scale`, rounded to a random pixel grid (binary views of
    120 to 600 pixels), plus smooth noise and white noise (fractions of the largest extent); the
    slopes and their changes recomputed from the noisy widths. With `hull` > 0, first
    `hull_profile` with that share (no random draw otherwise)."""
    if hull > 0:
        prof = hull_profile(prof, rng, hull)
    out = prof.copy()
    nv = len(preprocess.PROFILE_VIEWS)
    n = prof.shape[1]
    for v in range(nv):
        w = prof[v] * (1 + rng.uniform(-scale, scale))
        # widths counted on a pixel grid of 120 to 600 pixels along the largest extent (binary views)
        res = rng.uniform(120, 600)
        w = np.round(w * res) / res
        lf = cv2.resize(rng.normal(0, 1, (1, 1 + n // 16)).astype(np.float32).reshape(-1, 1), (1, n),
                        interpolation=cv2.INTER_CUBIC).ravel()
        w = w + (smooth * rng.uniform(0, 1) * lf + rng.normal(0, white, n)).astype(np.float32) * (prof[v] > 0)
        out[v] = np.maximum(w, 0)
        out[nv + v], out[2 * nv + v] = preprocess.slope_channels(out[v])
        out[3 * nv + v] = prof[3 * nv + v] + rng.normal(0, white, n).astype(np.float32) * (prof[v] > 0)
    return out


def _render_args(args: tuple) -> list[dict]:
    return render_product(*args)


def _render_all(fn, items: list, workers: int, log, chunksize: int, every: int, what: str) -> list:
    """``[fn(x) for x in items]``, in order, by ``workers`` forked processes when more than one;
    ``log`` told ``what`` (a format with one field: "i/n") every ``every`` items."""
    out: list = []

    def done(r) -> None:
        out.append(r)
        if log and len(out) % every == 0:
            log(what.format(f"{len(out)}/{len(items)}"))

    if workers > 1:
        from multiprocessing import get_context

        with get_context("fork").Pool(workers) as pool:
            for r in pool.imap(fn, items, chunksize=chunksize):
                done(r)
    else:
        for x in items:
            done(fn(x))
    return out


# ---- the dataset on disk -------------------------------------------------------------

def generate(out_dir: Path, seed: int, per_first_level: int, negatives: int, variants: int = 2,
             workers: int = 1, log=print, upright_first: bool = True, support: bool = False,
             hull_share: float = 0.0, box_wear: float = 0.0, families: tuple[str, ...] | None = None) -> Path:
    """Render the dataset into ``out_dir/dataset.npz`` (+ ``dataset.json``); returns the npz path.
    With `support`, each image's section-cue support function too (``support``, (n, DIRECTIONS));
    a share `hull_share` of the images with the visual hull's top and bottom views, a share
    `box_wear` of the boxes worn (`render_product`). With `families`, only the catalog products
    of those macro families of the plan (the same products as in the whole set, numbered again)."""
    import dataclasses
    import time

    t0 = time.time()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    specs = plan(seed, per_first_level, negatives)
    if families:
        specs = [dataclasses.replace(s, index=j)
                 for j, s in enumerate(x for x in specs if x.code and x.code[:2] in families)]
        if not specs:
            raise ValueError(f"no catalog products of families {', '.join(families)} in the plan")
    split = split_of(specs, seed)
    rendered = _render_all(_render_args, [(s, variants, 3.0, upright_first, support, hull_share, box_wear)
                                          for s in specs],
                           workers, log, chunksize=4, every=100, what="rendered {} products")
    names = ("front", "right", "top", "bottom")
    X, F, Pr, Sp, prod = [], [], [], [], []
    for s, rs in zip(specs, rendered):
        for r in rs:
            X.append(np.stack([r["canvases"][n] for n in names]))
            F.append(r["features"])
            Pr.append(r["profiles"])
            if support:
                Sp.append(r["support"])
            prod.append(s.index)
    path = out_dir / "dataset.npz"
    extra = {"support": np.asarray(Sp, np.float32)} if support else {}
    np.savez_compressed(
        path, **extra, images=np.asarray(X, np.uint8), features=np.asarray(F, np.float32),
        profiles=np.asarray(Pr, np.float32), product=np.asarray(prod, np.int32),
        code=np.array([s.code or "" for s in specs]), kind=np.array([s.kind for s in specs]),
        split=np.array([split[s.index] for s in specs]), views=np.array(names))
    (out_dir / "dataset.json").write_text(json.dumps({
        "seed": seed, "per_first_level": per_first_level, "negatives": negatives, "variants": variants,
        "products": len(specs), "images": len(X), "upright_first": upright_first, "canvas": preprocess.CANVAS,
        **({"hull_share": hull_share} if hull_share else {}),
        **({"box_wear": box_wear} if box_wear else {}),
        **({"families": list(families)} if families else {}),
        "splits": {k: sum(1 for v in split.values() if v == k) for k in SPLITS},
        "render_seconds": round(time.time() - t0, 1)}, indent=2))
    return path


def heldout_negatives(per_first_level: int) -> int:
    """Not-catalogable products of a held-out set of `per_first_level` products per first-level
    class (the issue's set: 105 for 50)."""
    return max(3, round(2.1 * per_first_level))


def generate_heldout(out_dir: Path, seed: int, per_first_level: int, negatives: int | None = None,
                     workers: int = 1, log=print, box_wear: float = 0.0,
                     families: tuple[str, ...] | None = None) -> Path:
    """A held-out test set (`generate`): one tilted rendering per product, none upright, with the
    section cue's support functions, as every evaluation of the shipped models reads it;
    ``negatives`` by default `heldout_negatives`; `box_wear` and `families` as `generate`'s."""
    n_neg = heldout_negatives(per_first_level) if negatives is None else negatives
    return generate(out_dir, seed, per_first_level, n_neg, 1, workers=workers, log=log, upright_first=False,
                    support=True, box_wear=box_wear, families=families)


def render_profiles(spec: ProductSpec, max_tilt_deg: float = 3.0) -> np.ndarray:
    """The profile curves (`preprocess.profile_curves`) of one product tilted as `render_product`
    tilts it, from its front and right views alone (a few milliseconds: no top or bottom view,
    no canvases)."""
    mesh = build_mesh(spec)
    m = tilt(mesh, np.random.default_rng(spec.seed + 1), max_tilt_deg)
    return preprocess.profile_curves(render_silhouettes(m, names=preprocess.PROFILE_VIEWS, coverage=True))


def generate_profiles(out_dir: Path, seed: int, per_first_level: int, families: tuple[str, ...],
                      workers: int = 1, log=print) -> Path:
    """The profile-curve set of the cascade's profile network: `per_first_level` products of every
    first-level class of `families` (the plan and split of `generate`, each product tilted once),
    into ``out_dir/profiles.npz`` (+ ``profiles.json``); returns the npz path."""
    import time

    t0 = time.time()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    specs = [s for s in plan(seed, per_first_level, 0) if s.code and s.code[:2] in families]
    if not specs:
        raise ValueError(f"no catalog products of families {', '.join(families)} to render")
    split = split_of(specs, seed)
    curves = _render_all(render_profiles, specs, workers, log, chunksize=16, every=2000,
                         what="profile curves of {} products")
    path = out_dir / "profiles.npz"
    np.savez_compressed(path, profiles=np.asarray(curves, np.float32), code=np.array([s.code for s in specs]),
                        split=np.array([split[s.index] for s in specs]))
    (out_dir / "profiles.json").write_text(json.dumps({
        "seed": seed, "per_first_level": per_first_level, "families": list(families), "products": len(specs),
        "splits": {k: sum(1 for s in specs if split[s.index] == k) for k in SPLITS},
        "render_seconds": round(time.time() - t0, 1)}, indent=2))
    return path


def load(path: Path) -> dict[str, np.ndarray]:
    d = np.load(path)
    return {k: d[k] for k in d.files}
