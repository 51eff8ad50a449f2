"""The section cue on the views of reconstructed products, not on exact renderings.

    .venv/bin/python benchmarks/section_cue.py [--n 8] [--seed 77] [--rig default]
                                               [--work /tmp/section-cue] [--docs docs]

The section cue (`pipeline/classify/section.py`) is calibrated and evaluated on top views drawn
from the exact meshes, roughened by a smooth error of up to 1 px. This checks it where it works:
--n random products of each kind of section (superellipse: 040101; rounded rectangle: 020102;
sharp rectangle: 020101) are captured by the simulated rig (--rig), reconstructed (calibrated
visual hull) and projected by the views stage at 0.2 mm per pixel, as a job of the station
would be; then the cue reads the top silhouette. Printed per product: the cue's features and
probabilities and the whole cascade's code; then per kind how often the cue named it. The jobs
are kept under --work (keyed by code, seed and index) for reruns. With --docs, the table goes to
DOCS/classifier/section-cue.md.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import catalog  # noqa: E402
from pipeline.classify import Cascade, read_silhouettes, section, views_scale  # noqa: E402

CODES = {"superellipse": "040101", "rounded": "020102", "sharp": "020101"}


def run_job(job: Path, mesh, rig: str, seed: int) -> float:
    """Capture, reconstruct and project one product into `job` (skipped when its views exist); seconds."""
    from pipeline.reconstruct import ReconstructConfig, reconstruct
    from pipeline.views import ViewsConfig, make_views
    from sim.capture import simulate_capture

    if (job / "views" / "views.json").is_file():
        return 0.0
    t0 = time.time()
    job.mkdir(parents=True, exist_ok=True)
    mesh.export(job / "product.ply")
    simulate_capture(job / "capture", job / "product.ply", rig=rig, seed=seed, depth=False)
    reconstruct(job / "capture", job, ReconstructConfig())
    make_views(job, ViewsConfig(color=False))
    return time.time() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=8, help="products of each kind")
    ap.add_argument("--seed", type=int, default=77)
    ap.add_argument("--rig", default="default", help="simulated rig preset")
    ap.add_argument("--work", type=Path, default=Path("/tmp/section-cue"))
    ap.add_argument("--docs", type=Path, help="write DOCS/classifier/section-cue.md")
    args = ap.parse_args()
    if args.n < 1:
        ap.error(f"--n must be at least 1, got {args.n}")
    cas = Cascade.load()
    if cas.section is None:
        sys.exit("the shipped models have no section cue (MANIFEST.json has no 'section' entry)")
    rng = np.random.default_rng(args.seed)
    rows = []
    for kind, code in CODES.items():
        a = catalog.get(code)
        for k in range(args.n):
            mesh = a.build(a.sample(rng)).mesh
            cap_seed = int(rng.integers(1 << 30))
            job = args.work / f"{code}-{args.seed}-{k}"
            dt = run_job(job, mesh, args.rig, cap_seed)
            sils = read_silhouettes(job / "views")
            scale = views_scale(job / "views", "top")
            t0 = time.perf_counter()
            feats = section.features(section.support_function(sils["top"], scale))
            ms = 1000 * (time.perf_counter() - t0)
            q = cas.section.probabilities(feats)
            res = cas.classify(sils, scale)
            got = section.KINDS[int(np.argmax(q))]
            rows.append({"code": code, "kind": kind, "k": k, "features": feats, "q": q, "got": got,
                         "archetype": res.archetype, "ms": ms})
            print(f"{code} #{k}: features {[round(float(x), 2) for x in feats]}, p {[round(float(x), 3) for x in q]} -> {got}; "
                  f"cascade {res.archetype}" + (f" (job {dt:.0f} s)" if dt else ""), flush=True)
    lines = [f"Section cue on reconstructed products: rig `{args.rig}`, calibrated visual hull, views at 0.2 mm "
             f"per pixel; {args.n} random products of each kind (seed {args.seed}); fit time median "
             f"{np.median([r['ms'] for r in rows]):.0f} ms.", "",
             "| kind (code) | cue right | median p of the right kind | least p of the right kind | cascade code right |",
             "| --- | --- | --- | --- | --- |"]
    for kind, code in CODES.items():
        rs = [r for r in rows if r["kind"] == kind]
        pk = [float(r["q"][section.KINDS.index(kind)]) for r in rs]
        lines.append(f"| {kind} ({code}) | {sum(r['got'] == kind for r in rs)}/{len(rs)} | {np.median(pk):.3f} | "
                     f"{min(pk):.3f} | {sum(r['archetype'] == code for r in rs)}/{len(rs)} |")
    print("\n".join(lines))
    if args.docs:
        out = args.docs / "classifier" / "section-cue.md"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text("# Section cue through the simulated rig\n\nWritten by `benchmarks/section_cue.py`.\n\n"
                       + "\n".join(lines) + "\n")
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
