"""`station train`'s argument checks (no torch needed: they come before any rendering or training)."""
from __future__ import annotations


def test_station_train_refuses_a_heldout_seed_it_trains_on(tmp_path):
    from typer.testing import CliRunner

    from station.cli import _load
    from station.cli.apps import app

    _load()
    for held in (5, 6, 7):  # --seed 5: the shared network's set, the profile curves, the section cue
        r = CliRunner().invoke(app, ["train", "--out", str(tmp_path / "run"), "--seed", "5", "--heldout-seed", str(held)])
        assert r.exit_code == 2, r.output
        assert "--heldout-seed must differ" in r.output and "section cue" in r.output
    assert not (tmp_path / "run").exists()


def test_station_train_draws_the_hull_share_the_report_takes_for_its_default():
    import inspect

    from training import dataset
    from station.cli import train_cmd

    opt = inspect.signature(train_cmd.train).parameters["hull_share"].default
    assert opt.default == dataset.HULL_SHARE


def test_station_train_gives_the_profile_network_the_hull_share_the_shipped_run_used():
    import inspect

    from training import dataset, run
    from station.cli import train_cmd

    opt = inspect.signature(train_cmd.train).parameters["profile_hull"].default
    assert opt.default == dataset.PROFILE_HULL_SHARE
    assert inspect.signature(run.run_training).parameters["profile_hull"].default == dataset.PROFILE_HULL_SHARE


def test_station_train_defaults_to_exact_boxes_and_renders_a_set_of_other_settings_again(tmp_path):
    import inspect
    import json

    from training import dataset, run
    from station.cli import train_cmd

    assert inspect.signature(train_cmd.train).parameters["box_wear"].default.default == dataset.BOX_WEAR_SHARE
    assert inspect.signature(run.run_training).parameters["box_wear"].default == dataset.BOX_WEAR_SHARE
    npz = tmp_path / "train" / "dataset.npz"
    want = {"seed": 1, "per_first_level": 10, "negatives": 5, "variants": 1, "hull_share": 0.0, "box_wear": 0.5}
    assert run.stale_training_set(npz, want) is None  # nothing rendered yet
    npz.parent.mkdir()
    npz.write_bytes(b"")
    # an older set's record has no box_wear: it was rendered with exact boxes
    (npz.parent / "dataset.json").write_text(json.dumps({"seed": 1, "per_first_level": 10, "negatives": 5,
                                                         "variants": 1}))
    assert run.stale_training_set(npz, want) == "box_wear 0.0, not 0.5"
    assert run.stale_training_set(npz, {**want, "box_wear": 0.0}) is None
    assert "seed 1, not 2" in run.stale_training_set(npz, {**want, "seed": 2, "box_wear": 0.0})
    (npz.parent / "dataset.json").write_text("{")
    assert "no readable dataset.json" in run.stale_training_set(npz, want)
