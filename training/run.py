"""The whole of `station train`: the data sets rendered (or reused), the shared network trained
(or reused), the profile network and its fusion weight, the section cue calibrated, the held-out
evaluation with onnxruntime, the confusion matrices and ``classifier.md``, and the models
installed."""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any, Callable

from pipeline.classify.errors import ClassifierModelError
from pipeline.classify.runtime import MANIFEST, PROFILE_FAMILIES, Cascade, load_manifest
from training import dataset, evaluate, report, section_fit
from training.profile_net import choose_fusion_weight, train_profile_net
from training.train import train, training_seeds

SECTION_PER_KIND = 1000  # products of each kind of section the section cue is calibrated on


def _render_sets(out: Path, seed: int, per_first_level: int, negatives: int, variants: int, hull_share: float,
                 box_wear: float, heldout_seed: int, heldout_per_first_level: int, heldout_negatives: int,
                 workers: int, log: Callable[[str], None]) -> tuple[Path, Path]:
    """The training and held-out sets of the run folder ``out``, rendered unless they are there
    (the training set again when it was rendered with other settings)."""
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
    return train_npz, held_npz


def _add_profile_net(manifest: dict[str, Any], out: Path, train_npz: Path, seed: int, per_first_level: int,
                     epochs: int, members: int, hull: float, workers: int, log: Callable[[str], None]) -> None:
    """The profile network trained on its own curves (seed ``seed + 1``, rendered unless they are
    there) into the run's models and entered in `manifest`, with the fusion weight chosen."""
    models = out / "models"
    prof_npz = out / "profiles" / "profiles.npz"
    if not prof_npz.is_file():
        log(f"rendering the profile curves (seed {seed + 1}) into {prof_npz.parent}")
        dataset.generate_profiles(prof_npz.parent, seed + 1, per_first_level, PROFILE_FAMILIES,
                                  workers=workers, log=log)
    entry = train_profile_net(prof_npz, models, epochs=epochs, members=members, workers=workers, hull=hull, log=log)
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


def _record_run(training: dict[str, Any], t0: float, t_data: float, reused: list[float | None], workers: int) -> None:
    """The run's times in the shared network's `training` record: rendering the data (what the
    renderings took when both sets were found rendered) and the whole run up to now."""
    training["data_seconds"] = round(t_data, 1)
    training["workers"] = workers
    if t_data < 1 and all(r is not None for r in reused):  # both sets found rendered: record what rendering took
        training["data_reused"] = True
        training["data_seconds"] = round(float(sum(reused)), 1)
    # data, training, export (not the evaluation)
    training["run_seconds"] = round(time.time() - t0, 1)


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
    train_npz, held_npz = _render_sets(out, seed, per_first_level, negatives, variants, hull_share, box_wear,
                                       heldout_seed, heldout_per_first_level, heldout_negatives, workers, log)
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
        _add_profile_net(manifest, out, train_npz, seed, profile_per_first_level, profile_epochs, profile_members,
                         profile_hull, workers, log)
    if "profile_net" in manifest:  # rendering its curves, training, export, the fusion weight
        manifest["profile_net"]["training"]["run_seconds"] = round(time.time() - t_profile, 1)
    manifest.pop("section", None)
    if section_per_kind > 0:
        manifest["section"] = calibrate_section(training_seeds(seed)[2], section_per_kind, workers, log, hull_share)
    # a reused shared network's record (its data, training and run times) stays that of the run that trained it
    if not reused_shared:
        _record_run(manifest["training"], t0, t_data, reused, workers)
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
    if time_limit_s or not (models / MANIFEST).is_file():
        return None
    try:
        man = load_manifest(models)
    except ClassifierModelError:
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
    out = Path(out)
    models = out / "models"
    held_npz = out / "heldout" / "dataset.npz"
    cascade = Cascade.load(models)
    manifest = cascade.manifest
    res = evaluate.evaluate(cascade, held_npz)
    manifest["heldout"] = {"data_seed": heldout_seed, **res["metrics"],
                           "network_ms_per_product": round(res["network_ms_per_product"], 3)}
    (models / "MANIFEST.json").write_text(json.dumps(manifest, indent=2) + "\n")  # the model file is unchanged
    (out / "heldout_predictions.json").write_text(json.dumps(res["rows"], indent=1))
    docs_dir = Path(docs_dir) if docs_dir is not None else out / "docs"
    figs = evaluate.write_confusions(res["rows"], docs_dir / report.FIG_DIR)
    report.write_report(docs_dir / report.REPORT, manifest, res, figs, report.FIG_DIR, extra_report)
    if install_dir is not None:
        install_dir = Path(install_dir)
        install_dir.mkdir(parents=True, exist_ok=True)
        for f in [*manifest["files"], "MANIFEST.json"]:
            shutil.copy2(models / f, install_dir / f)
        log(f"installed the models into {install_dir}")
    return res
