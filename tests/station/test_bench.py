"""`station bench`, small and real: two synthetic products and two real scans on the CI rig."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from station.bench import BenchConfig, BenchError, run_bench, summarize

from tests.sim.conftest import REAL_SCANS as SCANS
REAL = ("YcbTomatoSoupCan.ply", "YcbCrackerBox.ply")
# Regression guards for the whole chain at 320x240 on 25 views (about 0.8 px per mm).
# Measured: synthetic products with their code given 0.33 and 0.35 mm mean deviation; the
# real scans through the classifier 1.98 mm (soup can) and 4.3 mm (cracker box, taken for a
# linear bottle at this resolution).
MAX_MEAN_DEVIATION_MM = 8.0
MAX_SYNTHETIC_MEAN_MM = 1.0


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    real = root / "real"
    real.mkdir()
    manifest = json.loads((SCANS / "manifest.json").read_text())
    manifest["items"] = [i for i in manifest["items"] if i["file"] in REAL]
    (real / "manifest.json").write_text(json.dumps(manifest))
    for f in REAL:
        shutil.copy(SCANS / f, real)
    cfg = BenchConfig(out=root / "out", synthetic=2, seed=0, real=real, rig="ci", width=320, height=240,
                      given_code=True)
    return run_bench(cfg, log=lambda s: None), root / "out"


def test_bench_runs_and_reports(bench):
    doc, out = bench
    assert (out / "bench.md").read_text().startswith("# Benchmark")
    assert json.loads((out / "bench.json").read_text()) == doc
    assert [e["source"] for e in doc["products"]] == ["synthetic", "synthetic", "real", "real"]
    for e in doc["products"]:
        assert e["ok"], e.get("error")
        assert e["timings_s"]["total"] > 0
        if e["catalogable"]:  # a model was built and validated against the truth mesh
            assert set(e["deviation_mm"]) == {"median", "mean", "p95", "max"}
            assert all(np.isfinite(v) for v in e["deviation_mm"].values())
            assert e["deviation_mm"]["mean"] < MAX_MEAN_DEVIATION_MM, e
            assert e["mesh"]["triangles"] and e["mesh"]["reference_triangles"]
    for syn in doc["products"][:2]:
        assert syn["catalogable"] and "deviation_mm" in syn
        assert syn["archetype"] == syn["expected"]["archetype"] and syn["code_ok"]
        assert set(syn["param_abs_err_mm"]) <= set(syn["expected"]["parameters"])
        assert syn["deviation_mm"]["mean"] < MAX_SYNTHETIC_MEAN_MM, syn
    real = {e["product"].split("/")[-1]: e for e in doc["products"][2:]}
    assert all(e["catalogable"] for e in real.values()), real


def test_bench_summary_is_recomputable_from_the_job_folders(bench):
    doc, out = bench
    assert summarize(doc["products"]) == doc["summary"]
    for e in doc["products"]:
        if "deviation_mm" not in e:
            continue
        val = json.loads((out / e["folder"] / "job" / "validate" / "validation.json").read_text())
        assert val["mean_mm"] == e["deviation_mm"]["mean"]
        report = json.loads((out / e["folder"] / "job" / "report.json").read_text())
        assert report["archetype"] == e["archetype"]


def test_bench_bad_input(tmp_path):
    with pytest.raises(BenchError, match="nothing to run"):
        run_bench(BenchConfig(out=tmp_path))
    with pytest.raises(BenchError, match="manifest"):
        run_bench(BenchConfig(out=tmp_path, real=tmp_path))
