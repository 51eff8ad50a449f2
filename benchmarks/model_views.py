"""Speed of the views, measure and model stages on one finished job folder.

    python benchmarks/model_views.py JOB_DIR [--repeat 5] [--code CODE] [--no-step]

JOB_DIR holds a finished ``reconstruct`` stage (e.g. from ``station process``); the stages
are re-run in a copy of it, ``--repeat`` times each in this process. Prints the first run
(it pays the one-off costs of a fresh process: compiling or loading the rasteriser, loading
the CAD kernel for the STEP export) and the median of the others, with the stages' own
timings (stage.json), wall-clock and CPU seconds of this process (the CPU time is the figure
that compares on a machine whose cores are shared). Acceptance: views ~1 s; measure + model
< 1 s median.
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _timed(fn) -> tuple[float, float]:
    """(wall, CPU) seconds of fn(): on a machine whose cores are shared the CPU time of this
    process is the figure that compares."""
    t, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t, time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("job", type=Path)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--code", default=None, help="archetype to measure (default: the job's classify result, else truth)")
    ap.add_argument("--no-step", action="store_true", help="leave out model.step (no CAD kernel)")
    a = ap.parse_args()

    from pipeline.measure import measure_views
    from pipeline.model import ModelConfig, build_model
    from pipeline.views import make_views

    code = a.code
    if code is None:
        for p in (a.job / "classify" / "stage.json",):
            if p.is_file():
                code = json.loads(p.read_text()).get("results", {}).get("archetype")
    if code is None:
        raise SystemExit("no archetype: pass --code")
    with tempfile.TemporaryDirectory() as td:
        job = Path(td) / "job"
        job.mkdir()
        shutil.copytree(a.job / "reconstruct", job / "reconstruct")
        rows = {"views": [], "measure": [], "model": []}
        detail = {}
        for _ in range(a.repeat):
            for name in rows:
                shutil.rmtree(job / name, ignore_errors=True)
            rows["views"].append(_timed(lambda: make_views(job)))
            rows["measure"].append(_timed(lambda: measure_views(job, code)))
            rows["model"].append(_timed(lambda: build_model(job, ModelConfig(step=not a.no_step))))
            for name in rows:
                detail[name] = json.loads((job / name / "stage.json").read_text())["timings_s"]
        mm = [(m[0] + d[0], m[1] + d[1]) for m, d in zip(rows["measure"], rows["model"])]
        for name, t in list(rows.items()) + [("measure+model", mm)]:
            rest = t[1:] or t
            print(f"{name:14s} first {t[0][0]:.3f} s wall {t[0][1]:.3f} s CPU | median of the next {len(rest)}: "
                  f"{statistics.median(r[0] for r in rest):.3f} s wall {statistics.median(r[1] for r in rest):.3f} s CPU"
                  + (f" | last stage.json {detail[name]}" if name in detail else ""))


if __name__ == "__main__":
    main()
