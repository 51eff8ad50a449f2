"""Training of the classifier cascade (needs the ``train`` extra: torch).

One MobileNetV3-small backbone over the front, side, top and bottom silhouettes (4 channels)
and a 1-D CNN over the front and side silhouettes' profile curves (widths, slopes and slope
changes along the height: where the profiles stand), with the PCA symmetry measures joined
before three stage heads (catalogable; macro family and first level; second level). Training is multi-task: the family and second-level heads
learn from catalog products only. After training, one temperature per head is fitted on
the validation split (Guo et al., 2017) and the network is exported to ONNX.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from pipeline.classify import labels, preprocess
from pipeline.classify.runtime import MANIFEST, sha256
from training import dataset

VIEWS = ("front", "right", "top", "bottom")
HEADS = labels.STAGES


THREADS = 1
"""torch threads. Measured on this machine's 2 shared cores under load: 1 thread trained at 37 images/s,
2 threads at 2 images/s (the threads wait on each other while other processes hold the cores)."""


SECTION_PER_KIND = 1000  # products of each kind of section the section cue is calibrated on


def training_seeds(seed: int) -> tuple[int, int, int]:
    """The data seeds `run_training` uses for training seed `seed`: the shared network's set, the
    profile network's curves (``seed + 1``) and the section cue's calibration (``seed + 2``)."""
    return seed, seed + 1, seed + 2


def _torch():
    import torch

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


def _lr_at(lr: float, p: float) -> float:
    """Warm-up over the first 8% of the steps, then cosine decay (a function of the step count alone)."""
    cur = lr * (p / 0.08 if p < 0.08 else 0.5 * (1 + np.cos(np.pi * (p - 0.08) / 0.92)))
    return max(cur, lr * 1e-3)


def fit_temperature(logits: np.ndarray, y: np.ndarray) -> float:
    """The temperature minimising the validation negative log-likelihood (grid, then refine)."""
    from pipeline.classify.runtime import softmax

    def nll(t: float) -> float:
        p = softmax(logits, t)
        return float(-np.mean(np.log(np.clip(p[np.arange(len(y)), y], 1e-12, None))))

    grid = np.exp(np.linspace(np.log(0.3), np.log(10), 60))
    t = grid[int(np.argmin([nll(g) for g in grid]))]
    for g in np.linspace(t * 0.9, t * 1.1, 21):
        if nll(g) < nll(t):
            t = g
    return float(t)


def train(data_path: Path, out_dir: Path, seed: int = 0, epochs: int = 12, size: int = 64, width: float = 0.5,
          batch: int = 48, lr: float = 3e-3, log: Callable[[str], None] = print,
          time_limit_s: float | None = None, profiles: bool = True) -> dict[str, Any]:
    """Train on ``data_path`` (from `dataset.generate`); write ``model.onnx`` and ``MANIFEST.json``
    into ``out_dir``; returns the manifest."""
    torch = _torch()
    from torch import nn

    from training.net import MobileNetV3Small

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
    # class weights for the catalogable head (fewer negatives than catalog products)
    n_pos = int(Y["catalogable"][tr].sum())
    n_neg = len(tr) - n_pos
    w_cat = torch.tensor([len(tr) / (2 * max(n_neg, 1)), len(tr) / (2 * max(n_pos, 1))], dtype=torch.float32)
    losses = {"catalogable": nn.CrossEntropyLoss(weight=w_cat),
              "first_level": nn.CrossEntropyLoss(ignore_index=-1, label_smoothing=0.02),
              "second_level": nn.CrossEntropyLoss(ignore_index=-1, label_smoothing=0.02)}
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    steps = epochs * int(np.ceil(len(tr) / batch))
    def sub(a, idx):
        return None if a is None else a[idx]

    Xva, Fva, Pva = make_batch(data["images"][va], np.random.default_rng(seed + 1), size, sub(PR, va))
    best, best_state, history = -1.0, None, []
    t_start = time.time()
    step = 0
    done = False

    def progress() -> float:
        return min(step / steps, 1.0)

    def out_of_time() -> bool:
        return bool(time_limit_s) and time.time() - t_start >= time_limit_s

    stopped_early = False
    for ep in range(epochs):
        model.train()
        t0 = time.time()
        order = rng.permutation(tr)
        tot, seen = 0.0, 0
        for b in range(0, len(order), batch):
            p = progress()
            if p >= 1.0:
                done = True
                break
            # the schedule depends on the step count alone, never on the wall clock, so that a
            # rerun is the same run
            for g in opt.param_groups:
                g["lr"] = _lr_at(lr, p)
            idx = order[b:b + batch]
            if len(idx) < 2:  # batch norm needs two samples
                continue
            X, F, P = make_batch(data["images"][idx], rng, size, sub(PR, idx), data["features"][idx],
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
        acc = evaluate_logits(predict(model, Xva, Fva, Pva), {h: Y[h][va] for h in HEADS})
        vals = [v for v in acc.values() if v is not None]
        score = float(np.mean(vals)) if vals else 0.0
        history.append({"epoch": ep + 1, "loss": round(tot / max(seen, 1), 4), "val": acc,
                        "seconds": round(time.time() - t0, 1)})
        log(f"epoch {ep + 1}/{epochs}: loss {tot / max(seen, 1):.4f}, validation {acc}, {time.time() - t0:.0f} s")
        if score >= best:
            best = score
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        if done or progress() >= 1.0:
            break
        if out_of_time():
            stopped_early = True
            log(f"stopping after epoch {ep + 1} of {epochs}: the time limit of {time_limit_s:.0f} s is spent "
                f"(the learning rate had not decayed: this model is not what the full schedule gives)")
            break
    model.load_state_dict(best_state)
    model.eval()
    lv = predict(model, Xva, Fva, Pva)
    temps = {}
    for h in HEADS:
        m = Y[h][va] >= 0
        temps[h] = fit_temperature(lv[h][m], Y[h][va][m]) if m.any() else 1.0
    Xte, Fte, Pte = make_batch(data["images"][te], np.random.default_rng(seed + 2), size, sub(PR, te))
    acc_val = evaluate_logits(lv, {h: Y[h][va] for h in HEADS})
    acc_test = evaluate_logits(predict(model, Xte, Fte, Pte), {h: Y[h][te] for h in HEADS})
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx_path = out_dir / "cascade.onnx"
    export_onnx(model, onnx_path, size, prof_shape)
    n_params = int(sum(p.numel() for p in model.parameters()))
    manifest = {
        "format": 1,
        "model": onnx_path.name,
        "architecture": f"MobileNetV3-small, width {width}, shared backbone"
                        + (", 1-D CNN branch over the profile curves" if profiles else "") + ", 3 stage heads",
        "parameters": n_params,
        "input": size, "canvas": preprocess.CANVAS, "pad": preprocess.PAD, "views": list(VIEWS),
        "n_features": preprocess.N_FEATURES,
        **({"profile": {"views": list(preprocess.PROFILE_VIEWS), "channels": prof_shape[0], "samples": prof_shape[1],
                        "median": preprocess.PROFILE_MEDIAN, "slope_step": preprocess.SLOPE_STEP}}
           if profiles else {}),
        "codes": list(labels.all_codes()),
        "training": {"data_seed": meta["seed"], "torch_seed": seed, "epochs_run": len(history), "epochs": epochs,
                     "batch": batch, "lr": lr, "time_limit_s": time_limit_s,
                     "stopped_early": stopped_early, "steps": step, "products": meta["products"], "images": meta["images"],
                     "split_products": meta["splits"], "split_images": {"train": len(tr), "val": len(va), "test": len(te)},
                     "per_first_level": meta["per_first_level"], "negatives": meta["negatives"],
                     "variants": meta["variants"], "hull_share": meta.get("hull_share", 0.0),
                     **({"box_wear": meta["box_wear"]} if meta.get("box_wear") else {}),
                     "seconds": round(time.time() - t_start, 1), "history": history},
        "stages": {h: {"classes": list(classes[h]), "temperature": round(temps[h], 4),
                       "accuracy": {"val": acc_val[h], "test": acc_test[h]}} for h in HEADS},
        "files": {onnx_path.name: {"sha256": sha256(onnx_path), "bytes": onnx_path.stat().st_size}},
    }
    (out_dir / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


PROFILE_MODEL = "profile.onnx"
PROFILE_OUTPUT = "bottle_first_level"


def profile_classes() -> tuple[str, ...]:
    """The profile network's classes: the first levels of the bottle families."""
    from pipeline.classify.runtime import PROFILE_FAMILIES

    return tuple(c for c in labels.first_levels() if c[:2] in PROFILE_FAMILIES)


def _profile_data(data_path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """A profile set's curves, class indices (`profile_classes`), split and record, checked."""
    d = np.load(data_path)
    PR, codes, split = d["profiles"], d["code"], d["split"]
    meta = json.loads((Path(data_path).parent / "profiles.json").read_text())
    classes = profile_classes()
    y = np.array([classes.index(str(c)[:4]) for c in codes], np.int64)
    n_tr, n_va = int(np.sum(split == "train")), int(np.sum(split == "val"))
    if n_tr < 2 or n_va == 0:
        raise ValueError(f"{data_path} has {n_tr} training and {n_va} validation products: the profile network "
                         f"needs at least 2 and 1 (at least 3 products per class)")
    C, L = preprocess.PROFILE_CHANNELS, preprocess.PROFILE_SAMPLES
    if PR.shape[1:] != (C, L):
        raise ValueError(f"{data_path} holds profile curves of {PR.shape[1:]}, this station computes {(C, L)}: "
                         f"render the set again")
    return PR, y, split, meta


def _augmented(PR: np.ndarray, idx: np.ndarray, r: np.random.Generator, hull: float = 0.0) -> np.ndarray:
    return preprocess.condition_profiles(np.stack([dataset.augment_profiles(PR[i], r, hull=hull) for i in idx]))


def _net_logits(model, P: np.ndarray) -> np.ndarray:
    import torch

    model.eval()
    with torch.no_grad():
        out = np.concatenate([model(torch.from_numpy(P[b:b + 512])).numpy() for b in range(0, len(P), 512)])
    model.train()
    return out


def _train_profile_member(data_path: Path, seed: int, epochs: int, batch: int, lr: float, hull: float,
                          log: Callable[[str], None], tag: str = "") -> dict[str, Any]:
    """One profile network trained on ``data_path`` from torch seed `seed` (deterministic: one
    thread, deterministic kernels, a schedule of the step count), its curves given a hull's roof
    and base with share `hull` (`dataset.hull_profile`); its weights as numpy arrays."""
    torch = _torch()
    from torch import nn

    from training.net import ProfileNet

    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    rng = np.random.default_rng(seed)
    PR, y, split, _ = _profile_data(data_path)
    tr, va = np.flatnonzero(split == "train"), np.flatnonzero(split == "val")
    model = ProfileNet(preprocess.PROFILE_CHANNELS, preprocess.PROFILE_SAMPLES, len(profile_classes()))
    loss_fn = nn.CrossEntropyLoss()
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    steps = epochs * int(np.ceil(len(tr) / batch))
    Pva = _augmented(PR, va, np.random.default_rng(seed + 1), hull)
    t_start = time.time()
    step, history = 0, []
    for ep in range(epochs):
        t0 = time.time()
        order = rng.permutation(tr)
        tot, seen = 0.0, 0
        for b in range(0, len(order), batch):
            idx = order[b:b + batch]
            if len(idx) < 2:  # batch norm needs two samples
                continue
            for g in opt.param_groups:
                g["lr"] = _lr_at(lr, min(step / steps, 1.0))
            loss = loss_fn(model(torch.from_numpy(_augmented(PR, idx, rng, hull))), torch.from_numpy(y[idx]))
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            tot += float(loss.detach()) * len(idx)
            seen += len(idx)
        acc = round(float(np.mean(np.argmax(_net_logits(model, Pva), 1) == y[va])), 4)
        history.append({"epoch": ep + 1, "loss": round(tot / max(seen, 1), 4), "val": acc,
                        "seconds": round(time.time() - t0, 1)})
        log(f"profile network{tag}, epoch {ep + 1}/{epochs}: loss {tot / max(seen, 1):.4f}, validation {acc}, "
            f"{time.time() - t0:.0f} s")
    return {"torch_seed": seed, "steps": step, "seconds": round(time.time() - t_start, 1), "history": history,
            "val": history[-1]["val"] if history else None,
            "state": {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}}


def _member_job(args: tuple) -> dict[str, Any]:
    data_path, seed, epochs, batch, lr, hull, tag, queue = args  # progress lines go back through the queue
    return _train_profile_member(data_path, seed, epochs, batch, lr, hull, queue.put, tag)


MEMBER_FILE = "profile_member_{seed}.npz"
"""A trained member's weights and record, kept beside ``profile.onnx`` in the run's models folder
(not installed): the export folds the batch norms, so the ONNX file cannot give them back."""


def _member_key(meta: dict[str, Any], seed: int, epochs: int, batch: int, lr: float, hull: float = 0.0) -> str:
    """What a kept member was trained from: the profile set's record (its rendering time aside)
    and the training settings (the hull share only when there is one, so members trained before
    it existed keep their keys)."""
    data = {k: v for k, v in meta.items() if k != "render_seconds"}
    rec = {"data": data, "torch_seed": seed, "epochs": epochs, "batch": batch, "lr": lr,
           "channels": preprocess.PROFILE_CHANNELS, "samples": preprocess.PROFILE_SAMPLES}
    if hull > 0:
        rec["hull"] = float(hull)
    return json.dumps(rec, sort_keys=True)


def _save_member(path: Path, key: str, member: dict[str, Any]) -> None:
    rec = {k: v for k, v in member.items() if k != "state"}
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, __key__=np.array(key), __record__=np.array(json.dumps(rec)),
             **{f"state/{k}": v for k, v in member["state"].items()})
    tmp.replace(path)


def _load_member(path: Path, key: str) -> dict[str, Any] | None:
    """The member kept at ``path`` when it was trained from ``key`` (None otherwise)."""
    if not path.is_file():
        return None
    try:
        with np.load(path) as d:
            if str(d["__key__"]) != key:
                return None
            rec = json.loads(str(d["__record__"]))
            rec["state"] = {k[len("state/"):]: d[k].copy() for k in d.files if k.startswith("state/")}
    except (OSError, ValueError, KeyError):
        return None  # unreadable or from another version: trained again
    return rec


def train_profile_net(data_path: Path, out_dir: Path, seed: int = 0, epochs: int = 20, batch: int = 64,
                      lr: float = 3e-3, members: int = 1, workers: int = 1,
                      hull: float = dataset.PROFILE_HULL_SHARE, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train the profile network on ``data_path`` (from `dataset.generate_profiles`), every batch's
    curves augmented as the shared network's are; write ``profile.onnx`` into ``out_dir``; return
    its manifest entry (classes, temperature fitted on the validation split, accuracy).

    With `members` > 1 it is an ensemble (`net.ProfileEnsemble`): that many networks from torch
    seeds ``seed``, ``seed + 1``, ... on the same curves, their logits averaged, trained by up to
    `workers` processes at once (each on one thread, so the result does not depend on
    `workers`).

    A share `hull` of the training curves gets each of a visual hull's errors (`dataset.hull_profile`:
    a low roof over the top, a narrower base), and so do the validation and test curves the
    temperature and accuracy are measured on: the station reads its hull's curves."""
    torch = _torch()

    from training.net import ProfileEnsemble, ProfileNet

    if members < 1:
        raise ValueError(f"members must be at least 1, not {members}")
    PR, y, split, meta = _profile_data(data_path)
    classes = profile_classes()
    C, L = preprocess.PROFILE_CHANNELS, preprocess.PROFILE_SAMPLES
    t_start = time.time()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if not 0.0 <= hull <= 1.0:
        raise ValueError(f"hull must be a share from 0 to 1, not {hull}")
    keys = [_member_key(meta, seed + k, epochs, batch, lr, hull) for k in range(members)]
    files = [out_dir / MEMBER_FILE.format(seed=seed + k) for k in range(members)]
    kept = [_load_member(f, key) for f, key in zip(files, keys)]
    for k, m in enumerate(kept):
        if m is not None:
            m["reused"] = True
            log(f"profile network {k + 1}/{members}: reusing {files[k]} (trained from the same curves and settings)")
    jobs = [(Path(data_path), seed + k, epochs, batch, lr, hull, f" {k + 1}/{members}" if members > 1 else "")
            for k in range(members) if kept[k] is None]
    n_proc = max(1, min(workers, len(jobs)))
    if n_proc > 1:
        import queue as queue_mod
        from concurrent.futures import ProcessPoolExecutor
        from multiprocessing import get_context

        # forked, as torch's data loaders fork their workers (each then trains on one thread)
        ctx = get_context("fork")
        log(f"training {len(jobs)} profile networks, {n_proc} at a time")
        with ctx.Manager() as manager:
            q = manager.Queue()
            with ProcessPoolExecutor(n_proc, mp_context=ctx) as pool:
                futures = [pool.submit(_member_job, (*j, q)) for j in jobs]
                while not all(f.done() for f in futures) or not q.empty():
                    try:
                        log(q.get(timeout=0.5))
                    except queue_mod.Empty:
                        pass
                trained = [f.result() for f in futures]
    else:
        trained = [_train_profile_member(*j[:6], log, j[6]) for j in jobs]
    done = []
    for k in range(members):
        if kept[k] is None:
            kept[k] = trained.pop(0)
            _save_member(files[k], keys[k], kept[k])
        done.append(kept[k])
    nets = []
    for d in done:
        net = ProfileNet(C, L, len(classes))
        net.load_state_dict({k: torch.from_numpy(v) for k, v in d.pop("state").items()})
        nets.append(net.eval())
    model = nets[0] if members == 1 else ProfileEnsemble(nets)
    va, te = np.flatnonzero(split == "val"), np.flatnonzero(split == "test")
    lv = _net_logits(model, _augmented(PR, va, np.random.default_rng(seed + 1), hull))
    temperature = fit_temperature(lv, y[va])
    acc_val = round(float(np.mean(np.argmax(lv, 1) == y[va])), 4)
    acc_test = None
    if len(te):
        lt = _net_logits(model, _augmented(PR, te, np.random.default_rng(seed + 2), hull))
        acc_test = round(float(np.mean(np.argmax(lt, 1) == y[te])), 4)
    path = out_dir / PROFILE_MODEL
    model.eval()
    torch.onnx.export(model, (torch.zeros(2, C, L),), str(path), input_names=["profiles"],
                      output_names=[PROFILE_OUTPUT], dynamic_axes={"profiles": {0: "n"}, PROFILE_OUTPUT: {0: "n"}},
                      opset_version=17, dynamo=False)
    arch = ("1-D MobileNet-style CNN over the profile curves (the shared network's profile branch) "
            "and one linear head")
    if members > 1:
        arch = f"ensemble of {members} networks, their logits averaged, each a {arch}"
    return {
        "model": path.name,
        "output": PROFILE_OUTPUT,
        "architecture": arch,
        "members": members,
        "parameters": int(sum(p.numel() for p in model.parameters())),
        "classes": list(classes),
        "temperature": round(temperature, 4),
        "accuracy": {"val": acc_val, "test": acc_test},
        "training": {"data_seed": meta["seed"], "torch_seed": seed, "per_first_level": meta["per_first_level"],
                     "products": meta["products"], "split_products": meta["splits"], "epochs": epochs,
                     "batch": batch, "lr": lr, "hull": hull, "steps": done[0]["steps"], "seconds": round(time.time() - t_start, 1),
                     "processes": n_proc, "members": done},
        "sha256": sha256(path), "bytes": path.stat().st_size,
    }


FUSION_WEIGHTS = (0.0, 0.25, 0.5, 1.0)


def choose_fusion_weight(models_dir: Path, data_path: Path, seed: int = 0,
                         weights: tuple[float, ...] = FUSION_WEIGHTS) -> dict[str, Any]:
    """The weight of the shared network's first-level odds beside the profile network's
    (`runtime.fuse_first_level`) that classifies the validation split of the shared network's
    training set best (augmented as its training validated; ties go to the lower negative
    log-likelihood). Needs ``models_dir`` to hold both networks (manifest ``profile_net``)."""
    from pipeline.classify.runtime import Cascade, fuse_first_level, load_manifest, softmax

    man = load_manifest(models_dir)
    pn = man.get("profile_net")
    if not pn:
        raise ValueError(f"{models_dir} has no profile network to weigh")
    cas = Cascade(Path(models_dir), {**man, "profile_net": {**pn, "weight": 0.0}})
    data = dataset.load(data_path)
    split = data["split"][data["product"]]
    y = targets(data)["first_level"]
    va = np.flatnonzero((split == "val") & (y >= 0))
    if len(va) == 0:
        raise ValueError(f"{data_path} has no catalog products in its validation split to weigh the networks on")
    X, F, P = make_batch(data["images"][va], np.random.default_rng(seed + 1), cas.size, data["profiles"][va])
    lo = cas.logits_batch(X, F, P)
    st = man["stages"]["first_level"]
    classes = st["classes"]
    p_fl = softmax(lo["first_level"], st["temperature"])
    p_pr = softmax(lo[pn["output"]], pn["temperature"])
    rows = []
    for w in weights:
        fused = np.array([fuse_first_level(a, classes, b, pn["classes"], w) for a, b in zip(p_fl, p_pr)])
        acc = float(np.mean(np.argmax(fused, 1) == y[va]))
        nll = float(-np.mean(np.log(np.clip(fused[np.arange(len(va)), y[va]], 1e-12, None))))
        rows.append({"weight": w, "accuracy": round(acc, 4), "nll": round(nll, 4)})
    shared = round(float(np.mean(np.argmax(p_fl, 1) == y[va])), 4)
    best = max(rows, key=lambda r: (r["accuracy"], -r["nll"]))
    return {"weight": best["weight"], "validation": rows, "shared_alone": shared, "images": int(len(va))}


def predict(model, X: np.ndarray, F: np.ndarray, P: np.ndarray | None = None, batch: int = 128) -> dict[str, np.ndarray]:
    torch = _torch()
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
    torch = _torch()
    model.eval()
    x = torch.zeros(2, len(VIEWS), size, size)
    f = torch.zeros(2, preprocess.N_FEATURES)
    args, names = (x, f), ["image", "features"]
    if profile:
        args, names = (x, f, torch.zeros(2, *profile)), names + ["profiles"]
    torch.onnx.export(model, args, str(path), input_names=names, output_names=list(HEADS),
                      dynamic_axes={**{n: {0: "n"} for n in names}, **{h: {0: "n"} for h in HEADS}},
                      opset_version=17, dynamo=False)


def run_training(out: Path, seed: int = 1, per_first_level: int = 160, negatives: int = 400, variants: int = 1,
                 hull_share: float = dataset.HULL_SHARE, box_wear: float = dataset.BOX_WEAR_SHARE,
                 heldout_seed: int = 20261214,
                 heldout_per_first_level: int = 50, heldout_negatives: int = 105,
                 epochs: int = 40, size: int = 64, width: float = 0.5, workers: int = 2,
                 time_limit_s: float | None = None, docs_dir: Path | None = None, install_dir: Path | None = None,
                 log: Callable[[str], None] = print, extra_report: dict[str, str] | None = None,
                 profiles: bool = True, profile_per_first_level: int = 4000, profile_epochs: int = 20,
                 profile_members: int = 1, profile_hull: float = dataset.PROFILE_HULL_SHARE,
                 section_per_kind: int = SECTION_PER_KIND) -> dict[str, Any]:
    """The whole of `station train`: training set, training, held-out evaluation with the
    exported ONNX model (onnxruntime), confusion matrices and ``classifier.md``.

    With `profiles` (and `profile_per_first_level` > 0) the cascade gets its second network, the
    profile network (`train_profile_net`; `profile_members` networks averaged, trained by up to
    `workers` processes at once), trained on its own set of profile curves (seed ``seed + 1``,
    `profile_per_first_level` products per first level of the bottle families; a share
    `profile_hull` of its curves with a visual hull's roof and base, `dataset.hull_profile`).
    A share `hull_share` of the training images (and of the section cue's calibration products)
    shows the top and bottom views as the visual hull does (`dataset.hull_outline`), a share
    `box_wear` of its boxes is deformed like handled cartons (`wear.worn_box`); the held-out set
    stays exact.
    With `section_per_kind` > 0 the section cue (`section_fit`) is calibrated on products of its own
    seed (``seed + 2``), `section_per_kind` of each kind of section.
    A run folder whose ``models`` already hold the shared network trained with the same settings
    (an interrupted or extended run) reuses it."""
    if heldout_seed in training_seeds(seed):
        raise ValueError(f"the held-out seed must differ from the training seeds ({seed}; {seed + 1} for the profile "
                         f"network, {seed + 2} for the section cue), got {heldout_seed}")
    out = Path(out)
    t0 = time.time()
    train_npz = out / "train" / "dataset.npz"
    stale = stale_training_set(train_npz, {"seed": seed, "per_first_level": per_first_level, "negatives": negatives,
                                           "variants": variants, "hull_share": float(hull_share),
                                           "box_wear": float(box_wear)})
    if stale:
        log(f"the training set in {train_npz.parent} was rendered with other settings ({stale}): rendering it again")
        train_npz.unlink()
    if not train_npz.is_file():
        log(f"rendering the training set (seed {seed}) into {train_npz.parent}")
        dataset.generate(train_npz.parent, seed, per_first_level, negatives, variants, workers=workers, log=log,
                         upright_first=variants > 1, hull_share=hull_share, box_wear=box_wear)
    held_npz = out / "heldout" / "dataset.npz"
    if not held_npz.is_file():
        log(f"rendering the held-out set (seed {heldout_seed}) into {held_npz.parent}")
        dataset.generate_heldout(held_npz.parent, heldout_seed, heldout_per_first_level, heldout_negatives,
                                 workers=workers, log=log)
    t_data = time.time() - t0
    reused = [json.loads((p.parent / "dataset.json").read_text()).get("render_seconds") for p in (train_npz, held_npz)]
    models = out / "models"
    manifest = _trained_shared(models, seed, per_first_level, negatives, variants, epochs, size, width, profiles,
                               time_limit_s, hull_share, box_wear)
    reused_shared = manifest is not None
    if reused_shared:
        log(f"reusing the shared network in {models} (trained with the same data and settings)")
    else:
        manifest = train(train_npz, models, epochs=epochs, size=size, width=width, log=log,
                         time_limit_s=time_limit_s, profiles=profiles)
    manifest.pop("profile_net", None)
    manifest["files"] = {manifest["model"]: manifest["files"][manifest["model"]]}
    t_profile = time.time()
    if profiles and profile_per_first_level > 0:
        from pipeline.classify.runtime import PROFILE_FAMILIES

        prof_npz = out / "profiles" / "profiles.npz"
        if not prof_npz.is_file():
            log(f"rendering the profile curves (seed {seed + 1}) into {prof_npz.parent}")
            dataset.generate_profiles(prof_npz.parent, seed + 1, profile_per_first_level, PROFILE_FAMILIES,
                                      workers=workers, log=log)
        entry = train_profile_net(prof_npz, models, epochs=profile_epochs, members=profile_members,
                                  workers=workers, hull=profile_hull, log=log)
        entry["training"]["render_seconds"] = json.loads((prof_npz.parent / "profiles.json").read_text())["render_seconds"]
        entry["training"]["workers"] = workers
        manifest["files"][entry["model"]] = {"sha256": entry.pop("sha256"), "bytes": entry.pop("bytes")}
        manifest["profile_net"] = {**entry, "weight": 1.0}
        (models / "MANIFEST.json").write_text(json.dumps(manifest, indent=2) + "\n")
        fusion = choose_fusion_weight(models, train_npz)
        manifest["profile_net"]["weight"] = fusion["weight"]
        manifest["profile_net"]["fusion"] = fusion
        log(f"profile network: weight of the shared network's odds {fusion['weight']} "
            f"(validation first level {fusion['validation']}, shared network alone {fusion['shared_alone']})")
    if "profile_net" in manifest:  # rendering its curves, training, export, the fusion weight
        manifest["profile_net"]["training"]["run_seconds"] = round(time.time() - t_profile, 1)
    manifest.pop("section", None)
    if section_per_kind > 0:
        manifest["section"] = calibrate_section(training_seeds(seed)[2], section_per_kind, workers, log, hull_share)
    # a reused shared network's record (its data, training and run times) stays that of the run that trained it
    if not reused_shared:
        manifest["training"]["data_seconds"] = round(t_data, 1)
        manifest["training"]["workers"] = workers
        if t_data < 1 and all(r is not None for r in reused):  # both sets found rendered: record what rendering took
            manifest["training"]["data_reused"] = True
            manifest["training"]["data_seconds"] = round(float(sum(reused)), 1)
        # data, training, export (not the evaluation)
        manifest["training"]["run_seconds"] = round(time.time() - t0, 1)
    (models / "MANIFEST.json").write_text(json.dumps(manifest, indent=2) + "\n")
    res = finish(out, heldout_seed, docs_dir, install_dir, log, extra_report)
    log(f"done in {(time.time() - t0) / 60:.1f} min: held-out {res['metrics']}")
    return json.loads((out / "models" / "MANIFEST.json").read_text())


def stale_training_set(npz: Path, wanted: dict[str, Any]) -> str | None:
    """Why the training set rendered at `npz` (its ``dataset.json``) is not the one of settings
    `wanted` (seed, sizes, shares; a share missing from an older set's record is 0), or None when
    it is, or when there is none."""
    npz = Path(npz)
    if not npz.is_file():
        return None
    try:
        meta = json.loads((npz.parent / "dataset.json").read_text())
    except (OSError, ValueError):
        return "no readable dataset.json beside it"
    diff = []
    for k, v in wanted.items():
        have = meta.get(k, 0.0 if isinstance(v, float) else None)
        if have != v:
            diff.append(f"{k} {have}, not {v}")
    return "; ".join(diff) or None


def calibrate_section(seed: int, per_kind: int, workers: int = 2, log: Callable[[str], None] = print,
                      hull_share: float = 0.0) -> dict[str, Any]:
    """The manifest's ``section`` record: `section_fit.calibrate` with its running time."""
    from training import section_fit

    t0 = time.time()
    log(f"calibrating the section cue on {3 * per_kind} products (seed {seed})")
    rec = section_fit.calibrate(seed, per_kind, workers=workers, log=log, hull_share=hull_share)
    rec["run_seconds"] = round(time.time() - t0, 1)
    log(f"section cue: {rec['accuracy']:.2%} of its calibration products told apart by kind of section")
    return rec


def _trained_shared(models: Path, seed: int, per_first_level: int, negatives: int, variants: int, epochs: int,
                    size: int, width: float, profiles: bool, time_limit_s: float | None,
                    hull_share: float = 0.0, box_wear: float = 0.0) -> dict[str, Any] | None:
    """The manifest of ``models``' shared network when it was trained, whole and checksums right,
    with these settings (None otherwise: it is trained again)."""
    from pipeline.classify.errors import ModelError
    from pipeline.classify.runtime import load_manifest

    if time_limit_s or not (models / MANIFEST).is_file():
        return None
    try:
        man = load_manifest(models)
    except ModelError:
        return None
    t = man.get("training", {})
    same = (t.get("data_seed") == seed and t.get("per_first_level") == per_first_level
            and t.get("negatives") == negatives and t.get("variants") == variants and t.get("epochs") == epochs
            and float(t.get("hull_share", 0.0)) == float(hull_share)
            and float(t.get("box_wear", 0.0)) == float(box_wear)
            and not t.get("stopped_early") and man.get("input") == size
            and man.get("architecture", "").startswith(f"MobileNetV3-small, width {width},")
            and bool(man.get("profile")) == profiles)
    return man if same else None


def finish(out: Path, heldout_seed: int, docs_dir: Path | None = None, install_dir: Path | None = None,
           log: Callable[[str], None] = print, extra_report: dict[str, str] | None = None) -> dict[str, Any]:
    """Evaluate ``out/models`` on ``out/heldout`` with onnxruntime, record it in the manifest,
    write the confusion matrices and ``classifier.md``, optionally install the models."""
    import shutil

    from training import evaluate as ev, report
    from pipeline.classify.runtime import Cascade

    out = Path(out)
    models = out / "models"
    held_npz = out / "heldout" / "dataset.npz"
    cascade = Cascade.load(models)
    manifest = cascade.manifest
    res = ev.evaluate(cascade, held_npz)
    manifest["heldout"] = {"data_seed": heldout_seed, **res["metrics"],
                           "network_ms_per_product": round(res["network_ms_per_product"], 3)}
    (models / "MANIFEST.json").write_text(json.dumps(manifest, indent=2) + "\n")  # the model file is unchanged
    (out / "heldout_predictions.json").write_text(json.dumps(res["rows"], indent=1))
    docs_dir = Path(docs_dir) if docs_dir is not None else out / "docs"
    figs = ev.write_confusions(res["rows"], docs_dir / "classifier")
    report.write_report(docs_dir / "classifier.md", manifest, res, figs, "classifier", extra_report)
    if install_dir is not None:
        install_dir = Path(install_dir)
        install_dir.mkdir(parents=True, exist_ok=True)
        for f in [*manifest["files"], "MANIFEST.json"]:
            shutil.copy2(models / f, install_dir / f)
        log(f"installed the models into {install_dir}")
    return res
