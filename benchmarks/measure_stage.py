"""The measure stage's time on kept rig jobs, with and without pruning the candidates.

    .venv/bin/python benchmarks/measure_stage.py [--work /tmp/measure-rig/seed612-default] [--n 20]

Takes the first --n jobs kept by `benchmarks/measure_rig.py` under --work (their views and
classification), and runs the measure stage on each as the station runs it (the classifier's
candidates, `MeasureConfig` defaults), once with `prune_candidates` and once without, alternating
on the same job so that both see the same load. Prints the median and 90th percentile of the
stage's seconds each way, how many candidates each measured, and whether the chosen archetype
was the same.
"""
from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def run(job: Path, prune: bool, scratch: Path) -> tuple[float, int, str]:
    """(stage seconds, candidates measured, archetype chosen) of the measure stage on a copy of ``job``."""
    from station.stages import PipelineOptions, measure_stage

    j = scratch / ("pruned" if prune else "every")
    shutil.rmtree(j, ignore_errors=True)
    j.mkdir(parents=True)
    for d in ("views", "classify"):
        (j / d).symlink_to((job / d).resolve(), target_is_directory=True)
    t0 = time.perf_counter()
    measure_stage(j, PipelineOptions({"measure": {"prune_candidates": prune}}))
    dt = time.perf_counter() - t0
    res = json.loads((j / "measure" / "stage.json").read_text()).get("results") or {}
    fits = res.get("candidates") or []
    return dt, sum("skipped" not in f for f in fits) or 1, res.get("archetype") or ""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/measure-rig/seed612-default"))
    ap.add_argument("--n", type=int, default=20)
    a = ap.parse_args()
    jobs = sorted(p.parent.parent for p in a.work.glob("*/*/job/classify/stage.json"))
    jobs = [j for j in jobs if (j / "views" / "views.json").is_file()
            and json.loads((j / "classify" / "stage.json").read_text()).get("results", {}).get("archetype")]
    # one job of every archetype first, as the rows are planned
    jobs = sorted(jobs, key=lambda j: (j.parent.name, j.parent.parent.name))[: a.n]
    if not jobs:
        sys.exit(f"no kept jobs under {a.work}")
    t = {True: [], False: []}
    n = {True: 0, False: 0}
    same = 0
    with tempfile.TemporaryDirectory() as tmp:
        run(jobs[0], True, Path(tmp))  # the workers' start, outside the figures
        for job in jobs:
            out = {}
            for prune in (False, True):
                dt, k, code = run(job, prune, Path(tmp))
                t[prune].append(dt)
                n[prune] += k
                out[prune] = code
            same += out[True] == out[False]
            print(f"{job.parent.parent.name}/{job.parent.name}: every {t[False][-1]:.2f} s, pruned {t[True][-1]:.2f} s"
                  f" ({out[False]} / {out[True]})", flush=True)
    for prune in (False, True):
        v = t[prune]
        print(f"{'pruned' if prune else 'every candidate'}: median {statistics.median(v):.2f} s, "
              f"p90 {float(np.percentile(v, 90)):.2f} s, {n[prune]} candidates measured over {len(v)} jobs")
    print(f"same archetype chosen: {same}/{len(jobs)}")


if __name__ == "__main__":
    main()
