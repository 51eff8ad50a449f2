"""`station train`: build the training set from the simulated products and train the classifier cascade."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from station.cli.apps import app
from station.cli.common import EXIT_BAD_INPUT, emit_json, fail


@app.command("train")
def train(
    out: Path = typer.Option(..., "--out", help="Output folder: training and held-out sets, models/, docs/."),
    seed: int = typer.Option(1, "--seed", help="Seed of the training set."),
    heldout_seed: int = typer.Option(20261214, "--heldout-seed", help="Seed of the held-out test set (not --seed)."),
    per_class: int = typer.Option(160, "--per-class", min=3, help="Training products per first-level class."),
    negatives: int = typer.Option(400, "--negatives", min=3, help="Not-catalogable training products."),
    heldout_per_class: int = typer.Option(50, "--heldout-per-class", min=1, help="Held-out products per first-level class."),
    variants: int = typer.Option(1, "--variants", min=1, help="Renderings per training product (the first "
                                 "upright when more than one, the others tilted by up to 3 degrees)."),
    hull_share: float = typer.Option(0.0, "--hull-share", min=0.0, max=1.0, help="Share of the training images whose "
                                     "top and bottom views are drawn as the station's visual hull shows them (a random "
                                     "rig preset and placement; the rest exact)."),
    box_wear: float = typer.Option(0.5, "--box-wear", min=0.0, max=1.0, help="Share of the training set's boxes "
                                   "deformed like handled cartons: faces moved and bowed by smooth functions of "
                                   "height, rims rounded (in full for the bulging cartons, 0202; under a third of "
                                   "the least visible feature for the others)."),
    epochs: int = typer.Option(40, "--epochs", min=1, help="Training epochs."),
    size: int = typer.Option(64, "--size", min=32, max=224, help="Network input side, pixels."),
    width: float = typer.Option(0.5, "--width", min=0.25, max=1.5, help="MobileNetV3 width multiplier."),
    workers: int = typer.Option(2, "--workers", min=1, help="Processes rendering the data sets (and training the "
                                "profile networks)."),
    profiles: bool = typer.Option(True, "--profiles/--no-profiles", help="Second input branch: a 1-D CNN over the "
                                  "front and right silhouettes' profile curves (widths, slopes, centres)."),
    profile_per_class: int = typer.Option(4000, "--profile-per-class", min=0, help="Products per first level of the "
                                          "bottle families for the profile network, the cascade's second network "
                                          "(profile curves alone; 0: none)."),
    profile_epochs: int = typer.Option(20, "--profile-epochs", min=1, help="Training epochs of the profile network."),
    profile_members: int = typer.Option(1, "--profile-members", min=1, help="Profile networks trained from other "
                                        "seeds on the same curves, their logits averaged (up to --workers at once)."),
    profile_hull: float = typer.Option(0.5, "--profile-hull", min=0.0, max=1.0, help="Probability of each of a "
                                       "visual hull's errors on the profile network's training curves: a low roof over "
                                       "the top, a narrower base (0: exact curves)."),
    section_per_kind: int = typer.Option(1000, "--section-per-kind", min=0, help="Products of each kind of section "
                                         "(superellipse, rounded and sharp rectangle) the section cue is calibrated on "
                                         "(0: no section cue)."),
    time_limit: Optional[float] = typer.Option(None, "--time-limit", help="Stop training at the end of the epoch in "
                                               "which this many seconds are spent (the schedule does not follow it: "
                                               "such a model is marked stopped_early and is not the reproducible run)."),
    docs: Optional[Path] = typer.Option(None, "--docs", help="Folder for classifier.md and its plots (default OUT/docs)."),
    install: bool = typer.Option(False, "--install", help="Copy the trained model and MANIFEST.json into the "
                                 "shipped models folder (pipeline/classify/models)."),
    json_out: bool = typer.Option(False, "--json", help="Print the manifest as JSON."),
) -> None:
    """Build the training set from the simulated products and train the classifiers (ONNX)."""
    from training.train import training_seeds

    used = training_seeds(seed)
    if heldout_seed in used:
        fail(f"--heldout-seed must differ from the training seeds: --seed ({used[0]}), {used[1]} (the profile network's "
             f"curves) and {used[2]} (the section cue's calibration): the test set must be unseen", EXIT_BAD_INPUT)
    try:
        import torch  # noqa: F401
    except ImportError:
        fail("station train needs PyTorch: install the 'train' extra (pip install -e '.[train]')")
    from pipeline.classify.runtime import MODELS_DIR
    from training.dataset import heldout_negatives
    from training.run import run_training

    man = run_training(out, seed=seed, per_first_level=per_class, negatives=negatives,
                       variants=variants, hull_share=hull_share, box_wear=box_wear, heldout_seed=heldout_seed,
                       heldout_per_first_level=heldout_per_class,
                       heldout_negatives=heldout_negatives(heldout_per_class), epochs=epochs, size=size,
                       width=width, workers=workers, time_limit_s=time_limit, docs_dir=docs, profiles=profiles,
                       profile_per_first_level=profile_per_class, profile_epochs=profile_epochs,
                       profile_members=profile_members, profile_hull=profile_hull, section_per_kind=section_per_kind,
                       install_dir=MODELS_DIR if install else None,
                       log=(lambda m: None) if json_out else typer.echo)
    if json_out:
        emit_json(man)
