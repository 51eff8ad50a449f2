"""Confidence intervals of held-out figures and the report's table of larger held-out sets."""
import json

import pytest

from training import evaluate, report


def test_wilson_interval_matches_known_values():
    # 392 of 400, by the other closed form: (2k + z^2 -+ z sqrt(z^2 + 4k(1 - k/n))) / (2(n + z^2))
    # = (787.8416 -+ 11.6289) / 807.6832
    lo, hi = evaluate.wilson_interval(392, 400)
    assert lo == pytest.approx(0.961036, abs=2e-6) and hi == pytest.approx(0.989832, abs=2e-6)
    # all right: the upper end is 1, the lower end 1 - z^2 / (n + z^2)
    lo, hi = evaluate.wilson_interval(705, 705)
    assert hi == 1.0 and lo == pytest.approx(705 / (705 + 1.96 ** 2), abs=1e-9)
    # the interval narrows as the set grows, around the same share
    a, b = evaluate.wilson_interval(98, 100), evaluate.wilson_interval(980, 1000)
    assert b[1] - b[0] < (a[1] - a[0]) / 2


@pytest.mark.parametrize("k, n", [(5, 0), (-1, 10), (11, 10)])
def test_wilson_interval_refuses_impossible_counts(k, n):
    with pytest.raises(ValueError, match="0 <= k <= n"):
        evaluate.wilson_interval(k, n)


def _result(files, seed=7, first=(1573, 1600, 0.9831)):
    return {"seed": seed, "per_class": 200, "negatives": 420, "aug_seed": 12345, "files": files,
            "metrics": {"first_level_04_05": list(first), "code": [2269, 2400, 0.9454],
                        "catalogable": [2813, 2820, 0.9975], "family": [2331, 2400, 0.9712]}}


def test_larger_heldout_rows_only_for_the_manifests_own_files(tmp_path):
    files = {"cascade.onnx": "a" * 64, "profile.onnx": "b" * 64}
    manifest = {"files": {k: {"sha256": v, "bytes": 1} for k, v in files.items()}}
    (tmp_path / "heldout-7-200.json").write_text(json.dumps(_result(files)))
    (tmp_path / "heldout-8-200.json").write_text(json.dumps(_result({**files, "profile.onnx": "c" * 64}, seed=8)))
    (tmp_path / "heldout-9-200.json").write_text("{not json")
    rows = report.larger_heldout_lines(tmp_path, manifest)
    assert len(rows) == 1
    row = rows[0]
    assert "seed 7, 200 per class" in row and "98.3% (1573/1600)" in row
    lo, hi = evaluate.wilson_interval(1573, 1600)
    assert f"{100 * lo:.1f}-{100 * hi:.1f}%" in row
    assert f"({tmp_path.name}/heldout-7-200.md)" in row


def test_larger_heldout_rows_only_for_the_manifests_own_section_cue(tmp_path):
    files = {"cascade.onnx": "a" * 64}
    cue = {"kinds": ["superellipse", "rounded", "sharp"], "features": ["a", "b", "c"],
           "weights": [[0.0] * 4] * 3, "mean": [0.0] * 3, "scale": [1.0] * 3, "accuracy": 0.99}
    manifest = {"files": {k: {"sha256": v, "bytes": 1} for k, v in files.items()}, "section": cue}
    sig = report.section_signature(manifest)
    assert len(sig) == 64 and report.section_signature({"files": {}}) is None
    # the figures of another calibration (or of none) are not these models'
    other = report.section_signature({"section": {**cue, "weights": [[1.0] * 4] * 3}})
    assert other != sig
    # its record's own numbers (accuracy, run time) are not part of the model
    assert report.section_signature({"section": {**cue, "accuracy": 0.5}}) == sig
    (tmp_path / "heldout-7-200.json").write_text(json.dumps({**_result(files), "section": sig}))
    (tmp_path / "heldout-8-200.json").write_text(json.dumps({**_result(files, seed=8), "section": other}))
    (tmp_path / "heldout-9-200.json").write_text(json.dumps(_result(files, seed=9)))
    rows = report.larger_heldout_lines(tmp_path, manifest)
    assert len(rows) == 1 and "seed 7, 200 per class" in rows[0]
    assert len(report.larger_heldout_lines(tmp_path, {"files": manifest["files"]})) == 1  # seed 9: no cue
