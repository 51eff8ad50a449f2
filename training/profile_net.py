"""Training of the cascade's second network, the profile network (needs the ``train`` extra: torch).

It reads the first level of the bottle families from the profile curves alone, trained on a set
of curves of its own (`dataset.generate_profiles`); several networks from other torch seeds can be
averaged (`net.ProfileEnsemble`), trained side by side in processes of their own, and each trained
network is kept beside the model (`MEMBER_FILE`) so that a later run adds to them. The weight of
the shared network's odds beside it is chosen on the shared network's validation split
(`choose_fusion_weight`).
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from pipeline.classify import labels, preprocess
from pipeline.classify.runtime import (PROFILE_FAMILIES, Cascade, fuse_first_level, load_manifest, sha256,
                                       softmax)
from training import dataset
from training.train import fit_temperature, lr_at, make_batch, setup_torch, targets

PROFILE_MODEL = "profile.onnx"
PROFILE_OUTPUT = "bottle_first_level"


def profile_classes() -> tuple[str, ...]:
    """The profile network's classes: the first levels of the bottle families."""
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
    import torch  # the `train` extra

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
    torch = setup_torch()
    from torch import nn

    from training.net import ProfileNet  # torch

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
                g["lr"] = lr_at(lr, min(step / steps, 1.0))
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


def _train_side_by_side(jobs: list[tuple], n_proc: int, log: Callable[[str], None]) -> list[dict[str, Any]]:
    """The members of `jobs` trained by `n_proc` processes at once, their progress lines passed to `log`."""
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
            return [f.result() for f in futures]


def _members(data_path: Path, out_dir: Path, meta: dict[str, Any], seed: int, epochs: int, batch: int, lr: float,
             members: int, workers: int, hull: float, log: Callable[[str], None]) -> tuple[list[dict[str, Any]], int]:
    """The `members` networks from torch seeds ``seed``, ``seed + 1``, ...: those kept in ``out_dir``
    from the same curves and settings reused, the others trained (by up to `workers` processes)
    and kept there; with the number of processes that trained them."""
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
        trained = _train_side_by_side(jobs, n_proc, log)
    else:
        trained = [_train_profile_member(*j[:6], log, j[6]) for j in jobs]
    done = []
    for k in range(members):
        if kept[k] is None:
            kept[k] = trained.pop(0)
            _save_member(files[k], keys[k], kept[k])
        done.append(kept[k])
    return done, n_proc


def _assembled(torch, done: list[dict[str, Any]]):
    """The network of the trained members `done` (their weights taken out of their records): the one
    network, or their ensemble."""
    from training.net import ProfileEnsemble, ProfileNet  # torch

    nets = []
    for d in done:
        net = ProfileNet(preprocess.PROFILE_CHANNELS, preprocess.PROFILE_SAMPLES, len(profile_classes()))
        net.load_state_dict({k: torch.from_numpy(v) for k, v in d.pop("state").items()})
        nets.append(net.eval())
    return nets[0] if len(nets) == 1 else ProfileEnsemble(nets)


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
    torch = setup_torch()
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
    done, n_proc = _members(data_path, out_dir, meta, seed, epochs, batch, lr, members, workers, hull, log)
    model = _assembled(torch, done)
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
