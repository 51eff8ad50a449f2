"""Training of the classifier cascade's shared network (needs the ``train`` extra: torch).

One MobileNetV3-small backbone over the front, side, top and bottom silhouettes (4 channels)
and a 1-D CNN over the front and side silhouettes' profile curves (widths, slopes and slope
changes along the height: where the profiles stand), with the PCA symmetry measures joined
before three stage heads (catalogable; macro family and first level; second level). Training is multi-task: the family and second-level heads
learn from catalog products only. After training, one temperature per head is fitted on
the validation split (Guo et al., 2017) and the network is exported to ONNX.

The cascade's second network, the profile network, is trained by `training.profile_net`; the
whole `station train` run (data sets, both networks, the section cue, evaluation, report) is
`training.run`.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from pipeline.classify import labels, preprocess
from pipeline.classify.runtime import MANIFEST, sha256, softmax
from training import dataset

VIEWS = ("front", "right", "top", "bottom")
HEADS = labels.STAGES


THREADS = 1
"""torch threads. Measured on this machine's 2 shared cores under load: 1 thread trained at 37 images/s,
2 threads at 2 images/s (the threads wait on each other while other processes hold the cores)."""


def training_seeds(seed: int) -> tuple[int, int, int]:
    """The data seeds `run.run_training` uses for training seed `seed`: the shared network's set, the
    profile network's curves (``seed + 1``) and the section cue's calibration (``seed + 2``)."""
    return seed, seed + 1, seed + 2


def setup_torch():
    """torch, set up as both networks train: denormals flushed, `THREADS` threads."""
    import torch  # the `train` extra: imported only where a network is trained or exported

    torch.set_flush_denormal(True)  # without it training slows about tenfold after the first epoch
    torch.set_num_threads(THREADS)
    return torch


def targets(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-image class indices of each head (-1 where the head does not apply)."""
    codes = data["code"][data["product"]]
    fl = labels.stage_classes("first_level")
    sl = labels.stage_classes("second_level")
    y_cat = np.array([1 if c else 0 for c in codes], np.int64)
    y_fl = np.array([fl.index(c[:4]) if c else -1 for c in codes], np.int64)
    y_sl = np.array([sl.index(c[4:]) if c else -1 for c in codes], np.int64)
    return {"catalogable": y_cat, "first_level": y_fl, "second_level": y_sl}


IMAGE_AUGMENT_SHARE = 0.5
"""Share of training images augmented in each epoch (the others as rendered, with their stored
symmetry features): image augmentation is most of an epoch's time on one core, and the profile
curves, always augmented, carry the first- and second-level features."""


def make_batch(images: np.ndarray, rng: np.random.Generator | None, size: int,
               profiles: np.ndarray | None = None, features: np.ndarray | None = None,
               augment_share: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(n, 4, size, size) float32 inputs, (n, F) symmetry features and (n, C, L) profile curves
    (None without `profiles`), augmented when `rng` is given (the images with probability
    `augment_share` each when their stored `features` are given)."""
    X = np.empty((len(images), len(VIEWS), size, size), np.float32)
    F = np.empty((len(images), preprocess.N_FEATURES), np.float32)
    P = None
    if profiles is not None:
        P = np.stack([dataset.augment_profiles(p, rng) for p in profiles]) if rng is not None else \
            np.asarray(profiles, np.float32).copy()
        P = preprocess.condition_profiles(P)
    for i, im in enumerate(images):
        aug = rng is not None and (features is None or rng.random() < augment_share)
        cans = {}
        for k, v in enumerate(VIEWS):
            c = im[k]
            if aug:
                c = dataset.augment(c, rng)
                if not c.any():
                    c = im[k]
            cans[v] = c
            X[i, k] = preprocess.to_input(c, size)
        F[i] = preprocess.symmetry_features(cans) if aug or features is None else features[i]
    return X, F, P


def lr_at(lr: float, p: float) -> float:
    """Warm-up over the first 8% of the steps, then cosine decay (a function of the step count alone)."""
    cur = lr * (p / 0.08 if p < 0.08 else 0.5 * (1 + np.cos(np.pi * (p - 0.08) / 0.92)))
    return max(cur, lr * 1e-3)


def fit_temperature(logits: np.ndarray, y: np.ndarray) -> float:
    """The temperature minimising the validation negative log-likelihood (grid, then refine)."""
    def nll(t: float) -> float:
        p = softmax(logits, t)
        return float(-np.mean(np.log(np.clip(p[np.arange(len(y)), y], 1e-12, None))))

    grid = np.exp(np.linspace(np.log(0.3), np.log(10), 60))
    t = grid[int(np.argmin([nll(g) for g in grid]))]
    for g in np.linspace(t * 0.9, t * 1.1, 21):
        if nll(g) < nll(t):
            t = g
    return float(t)


def _rows(a: np.ndarray | None, idx: np.ndarray) -> np.ndarray | None:
    return None if a is None else a[idx]


def _head_losses(torch, y_cat: np.ndarray) -> dict[str, Any]:
    """Each head's loss: the catalogable head's classes weighted (fewer negatives than catalog
    products among the training labels `y_cat`), the others smoothed and skipping -1."""
    from torch import nn

    n_pos = int(y_cat.sum())
    n_neg = len(y_cat) - n_pos
    w_cat = torch.tensor([len(y_cat) / (2 * max(n_neg, 1)), len(y_cat) / (2 * max(n_pos, 1))], dtype=torch.float32)
    return {"catalogable": nn.CrossEntropyLoss(weight=w_cat),
            "first_level": nn.CrossEntropyLoss(ignore_index=-1, label_smoothing=0.02),
            "second_level": nn.CrossEntropyLoss(ignore_index=-1, label_smoothing=0.02)}


def _train_epoch(torch, model, opt, losses: dict[str, Any], data: dict[str, np.ndarray], Y: dict[str, np.ndarray],
                 PR: np.ndarray | None, order: np.ndarray, size: int, batch: int, lr: float,
                 rng: np.random.Generator, step: int, steps: int) -> tuple[float, int, int, bool]:
    """One pass over the training images in `order`, from step `step` of `steps`: (summed loss,
    images seen, the step count after it, whether the schedule ended within it)."""
    tot, seen = 0.0, 0
    for b in range(0, len(order), batch):
        p = min(step / steps, 1.0)
        if p >= 1.0:
            return tot, seen, step, True
        # the schedule depends on the step count alone, never on the wall clock, so that a
        # rerun is the same run
        for g in opt.param_groups:
            g["lr"] = lr_at(lr, p)
        idx = order[b:b + batch]
        if len(idx) < 2:  # batch norm needs two samples
            continue
        X, F, P = make_batch(data["images"][idx], rng, size, _rows(PR, idx), data["features"][idx],
                             IMAGE_AUGMENT_SHARE)
        out = model(torch.from_numpy(X), torch.from_numpy(F), None if P is None else torch.from_numpy(P))
        loss = 0.0
        for h, o in zip(HEADS, out):
            y = torch.from_numpy(Y[h][idx])
            if (y >= 0).any():
                loss = loss + losses[h](o, y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        tot += float(loss.detach()) * len(idx)
        seen += len(idx)
    return tot, seen, step, False


def _fit(torch, model, opt, losses: dict[str, Any], data: dict[str, np.ndarray], Y: dict[str, np.ndarray],
         PR: np.ndarray | None, tr: np.ndarray, val: tuple, epochs: int, size: int, batch: int, lr: float,
         rng: np.random.Generator, t_start: float, time_limit_s: float | None,
         log: Callable[[str], None]) -> tuple[dict[str, Any], list[dict[str, Any]], int, bool]:
    """The epochs of training on the images `tr`, validated on `val` (inputs and labels) after
    each: (the best epoch's weights, the history, the steps taken, whether the time limit
    stopped it before the schedule ended)."""
    Xva, Fva, Pva, yva = val
    steps = epochs * int(np.ceil(len(tr) / batch))
    best, best_state, history = -1.0, None, []
    step = 0
    for ep in range(epochs):
        model.train()
        t0 = time.time()
        order = rng.permutation(tr)
        tot, seen, step, done = _train_epoch(torch, model, opt, losses, data, Y, PR, order, size, batch, lr, rng,
                                             step, steps)
        acc = evaluate_logits(predict(model, Xva, Fva, Pva), yva)
        vals = [v for v in acc.values() if v is not None]
        score = float(np.mean(vals)) if vals else 0.0
        history.append({"epoch": ep + 1, "loss": round(tot / max(seen, 1), 4), "val": acc,
                        "seconds": round(time.time() - t0, 1)})
        log(f"epoch {ep + 1}/{epochs}: loss {tot / max(seen, 1):.4f}, validation {acc}, {time.time() - t0:.0f} s")
        if score >= best:
            best = score
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        if done or min(step / steps, 1.0) >= 1.0:
            break
        if bool(time_limit_s) and time.time() - t_start >= time_limit_s:
            log(f"stopping after epoch {ep + 1} of {epochs}: the time limit of {time_limit_s:.0f} s is spent "
                f"(the learning rate had not decayed: this model is not what the full schedule gives)")
            return best_state, history, step, True
    return best_state, history, step, False


def _shared_manifest(model, onnx_path: Path, meta: dict[str, Any], classes: dict[str, tuple[str, ...]],
                     prof_shape: tuple[int, int] | None, temps: dict[str, float], acc: dict[str, dict],
                     splits: dict[str, int], run: dict[str, Any]) -> dict[str, Any]:
    """The manifest of a trained shared network exported to ``onnx_path`` (`meta`: its data set's
    record; `acc`: validation and test accuracy per head; `run`: the training's settings and record)."""
    n_params = int(sum(p.numel() for p in model.parameters()))
    profiles = prof_shape is not None
    return {
        "format": 1,
        "model": onnx_path.name,
        "architecture": f"MobileNetV3-small, width {run['width']}, shared backbone"
                        + (", 1-D CNN branch over the profile curves" if profiles else "") + ", 3 stage heads",
        "parameters": n_params,
        "input": run["size"], "canvas": preprocess.CANVAS, "pad": preprocess.PAD, "views": list(VIEWS),
        "n_features": preprocess.N_FEATURES,
        **({"profile": {"views": list(preprocess.PROFILE_VIEWS), "channels": prof_shape[0], "samples": prof_shape[1],
                        "median": preprocess.PROFILE_MEDIAN, "slope_step": preprocess.SLOPE_STEP}}
           if profiles else {}),
        "codes": list(labels.all_codes()),
        "training": {"data_seed": meta["seed"], "torch_seed": run["seed"], "epochs_run": len(run["history"]),
                     "epochs": run["epochs"], "batch": run["batch"], "lr": run["lr"], "time_limit_s": run["time_limit_s"],
                     "stopped_early": run["stopped_early"], "steps": run["steps"], "products": meta["products"],
                     "images": meta["images"], "split_products": meta["splits"], "split_images": splits,
                     "per_first_level": meta["per_first_level"], "negatives": meta["negatives"],
                     "variants": meta["variants"], "hull_share": meta.get("hull_share", 0.0),
                     **({"box_wear": meta["box_wear"]} if meta.get("box_wear") else {}),
                     "seconds": run["seconds"], "history": run["history"]},
        "stages": {h: {"classes": list(classes[h]), "temperature": round(temps[h], 4),
                       "accuracy": {"val": acc["val"][h], "test": acc["test"][h]}} for h in HEADS},
        "files": {onnx_path.name: {"sha256": sha256(onnx_path), "bytes": onnx_path.stat().st_size}},
    }


def train(data_path: Path, out_dir: Path, seed: int = 0, epochs: int = 12, size: int = 64, width: float = 0.5,
          batch: int = 48, lr: float = 3e-3, log: Callable[[str], None] = print,
          time_limit_s: float | None = None, profiles: bool = True) -> dict[str, Any]:
    """Train on ``data_path`` (from `dataset.generate`); write ``model.onnx`` and ``MANIFEST.json``
    into ``out_dir``; returns the manifest."""
    torch = setup_torch()
    from training.net import MobileNetV3Small  # torch

    # one seed fixes the initial weights, the batch order and every augmentation; with one thread and
    # deterministic kernels the same command on the same data trains the same network, bit for bit
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    rng = np.random.default_rng(seed)
    data = dataset.load(data_path)
    meta = json.loads((Path(data_path).parent / "dataset.json").read_text())
    split = data["split"][data["product"]]
    Y = targets(data)
    classes = {h: labels.stage_classes(h) for h in HEADS}
    prof_shape = (preprocess.PROFILE_CHANNELS, preprocess.PROFILE_SAMPLES) if profiles else None
    if profiles and "profiles" not in data:
        raise ValueError(f"{data_path} has no profile curves: render it again (or train without profiles)")
    PR = data["profiles"] if profiles else None
    model = MobileNetV3Small(len(VIEWS), tuple(len(classes[h]) for h in HEADS), preprocess.N_FEATURES, width=width,
                             profile=prof_shape)
    tr = np.flatnonzero(split == "train")
    va = np.flatnonzero(split == "val")
    te = np.flatnonzero(split == "test")
    losses = _head_losses(torch, Y["catalogable"][tr])
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    Xva, Fva, Pva = make_batch(data["images"][va], np.random.default_rng(seed + 1), size, _rows(PR, va))
    y_va = {h: Y[h][va] for h in HEADS}
    t_start = time.time()
    best_state, history, step, stopped_early = _fit(torch, model, opt, losses, data, Y, PR, tr,
                                                    (Xva, Fva, Pva, y_va), epochs, size, batch, lr, rng,
                                                    t_start, time_limit_s, log)
    model.load_state_dict(best_state)
    model.eval()
    lv = predict(model, Xva, Fva, Pva)
    temps = {}
    for h in HEADS:
        m = Y[h][va] >= 0
        temps[h] = fit_temperature(lv[h][m], Y[h][va][m]) if m.any() else 1.0
    Xte, Fte, Pte = make_batch(data["images"][te], np.random.default_rng(seed + 2), size, _rows(PR, te))
    acc = {"val": evaluate_logits(lv, y_va),
           "test": evaluate_logits(predict(model, Xte, Fte, Pte), {h: Y[h][te] for h in HEADS})}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx_path = out_dir / "cascade.onnx"
    export_onnx(model, onnx_path, size, prof_shape)
    run = {"seed": seed, "epochs": epochs, "size": size, "width": width, "batch": batch, "lr": lr,
           "time_limit_s": time_limit_s, "stopped_early": stopped_early, "steps": step, "history": history,
           "seconds": round(time.time() - t_start, 1)}
    manifest = _shared_manifest(model, onnx_path, meta, classes, prof_shape, temps, acc,
                                {"train": len(tr), "val": len(va), "test": len(te)}, run)
    (out_dir / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def predict(model, X: np.ndarray, F: np.ndarray, P: np.ndarray | None = None, batch: int = 128) -> dict[str, np.ndarray]:
    torch = setup_torch()
    model.eval()
    outs: dict[str, list[np.ndarray]] = {h: [] for h in HEADS}
    with torch.no_grad():
        for b in range(0, len(X), batch):
            o = model(torch.from_numpy(X[b:b + batch]), torch.from_numpy(F[b:b + batch]),
                      None if P is None else torch.from_numpy(P[b:b + batch]))
            for h, t in zip(HEADS, o):
                outs[h].append(t.numpy())
    model.train()
    return {h: np.concatenate(v) for h, v in outs.items()}


def evaluate_logits(logits: dict[str, np.ndarray], y: dict[str, np.ndarray]) -> dict[str, float]:
    acc = {}
    for h in HEADS:
        m = y[h] >= 0
        acc[h] = round(float(np.mean(np.argmax(logits[h][m], 1) == y[h][m])), 4) if m.any() else None
    return acc


def export_onnx(model, path: Path, size: int, profile: tuple[int, int] | None = None) -> None:
    """ONNX with inputs ``image``, ``features`` (and ``profiles`` when `profile` = (C, L)), one output per stage."""
    torch = setup_torch()
    model.eval()
    x = torch.zeros(2, len(VIEWS), size, size)
    f = torch.zeros(2, preprocess.N_FEATURES)
    args, names = (x, f), ["image", "features"]
    if profile:
        args, names = (x, f, torch.zeros(2, *profile)), names + ["profiles"]
    torch.onnx.export(model, args, str(path), input_names=names, output_names=list(HEADS),
                      dynamic_axes={**{n: {0: "n"} for n in names}, **{h: {0: "n"} for h in HEADS}},
                      opset_version=17, dynamo=False)
