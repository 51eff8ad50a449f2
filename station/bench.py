"""`station bench`: capture and process products end to end on the simulated rig, validate
each model against its truth mesh, and report (bench.json, bench.md).

Every product runs in its own folder ``products/<id>/`` (``capture/`` and ``job/``); a failure
of one is recorded in its entry, not fatal. Every figure of ``bench.json`` can be recomputed
from those folders (``job/report.json``, ``job/validate/validation.json``,
``capture/truth/truth.json``); see docs/bench.md for the fields.
"""
from __future__ import annotations

import json
import resource
import shutil
import statistics
import time
import traceback
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from station.errors import StationError

#: The paper's figures (section 4), for comparison in bench.md.
PAPER = {"attribution": 0.90, "deviation_mm": 1.0, "seconds_per_product": 20.0}


class BenchError(StationError):
    """A benchmark option or the real-scan manifest is not what `station bench` expects."""


@dataclass
class BenchConfig:
    """What `station bench` runs."""

    out: Path
    synthetic: int = 0          #: random catalog products
    seed: int = 0               #: seed of the products, placements and sensor noise
    real: Path | None = None    #: folder holding manifest.json and the scans it lists
    rig: str = "default"        #: simulated rig preset (default, ci)
    width: int | None = None    #: image size override (pixels)
    height: int | None = None
    given_code: bool = False    #: give the true archetype to the pipeline (measurement alone)


@dataclass
class Item:
    id: str
    source: str                          # "synthetic" or "real"
    product: str                         # archetype code or mesh file
    params: dict[str, float] | None = None
    expected: dict[str, Any] = field(default_factory=dict)


def _manifest(real: Path) -> list[Item]:
    path = Path(real) / "manifest.json"
    try:
        doc = json.loads(path.read_text())
        entries = doc["items"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise BenchError(f"{path}: expected a manifest with an 'items' list ({exc})") from None
    items = []
    for e in entries:
        try:
            f = Path(real) / e["file"]
            expected = {"catalogable": bool(e["catalogable"]), "families": list(e.get("family") or []),
                        "rotational": bool(e.get("rotational", False))}
        except (KeyError, TypeError) as exc:
            raise BenchError(f"{path}: item {e!r} lacks {exc}") from None
        if not f.is_file():
            raise BenchError(f"{path}: listed scan {f} does not exist")
        items.append(Item(f"real_{f.stem}", "real", str(f), None, expected))
    return items


def plan(cfg: BenchConfig) -> list[Item]:
    """The products of a run: `synthetic` random archetypes, then the manifest's scans."""
    import catalog

    if cfg.synthetic < 0:
        raise BenchError(f"--synthetic must be 0 or more, got {cfg.synthetic}")
    rng = np.random.default_rng([cfg.seed, 7001])
    archs = catalog.archetypes()
    items = []
    for i in range(cfg.synthetic):
        arch = archs[int(rng.integers(len(archs)))]
        params = arch.sample(rng)
        items.append(Item(f"syn{i:03d}_{arch.code}", "synthetic", arch.code, params,
                          {"catalogable": True, "archetype": arch.code, "parameters": params}))
    if cfg.real is not None:
        items += _manifest(cfg.real)
    if not items:
        raise BenchError("nothing to run: give --synthetic N and/or --real DIR")
    return items


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _score(item: Item, report: dict[str, Any]) -> dict[str, Any]:
    """Correctness of the classification and parameter errors of one product."""
    got = report.get("archetype")
    exp = item.expected
    out: dict[str, Any] = {"catalogable_ok": bool(report.get("catalogable")) == exp["catalogable"]}
    if item.source == "synthetic":
        code = exp["archetype"]
        out.update(code_ok=got == code, first_level_ok=bool(got) and got[:4] == code[:4],
                   family_ok=bool(got) and got[:2] == code[:2])
        if got == code:
            meas = report.get("parameters") or {}
            out["param_abs_err_mm"] = {k: abs(float(meas[k]) - float(v)) for k, v in exp["parameters"].items()
                                       if k in meas and k not in ("squareness",)}
    else:
        out["family_ok"] = (not exp["catalogable"]) or (bool(got) and got[:2] in exp["families"])
    return out


def run_one(item: Item, cfg: BenchConfig, rig) -> dict[str, Any]:
    """Capture, process and validate one product; its bench.json entry."""
    from sim.capture import simulate_capture
    from station.process import process_capture
    from station.rig import keep_frame

    root = cfg.out / "products" / item.id
    entry: dict[str, Any] = {"id": item.id, "source": item.source, "product": item.product,
                             "expected": item.expected, "folder": str(root.relative_to(cfg.out)), "ok": False}
    seed = (cfg.seed * 1_000_003 + zlib.crc32(item.id.encode())) % 2**31
    t0 = time.perf_counter()
    try:
        cap = root / "capture"
        if not (cap / "capture.json").is_file():
            shutil.rmtree(cap, ignore_errors=True)
            # the frames handed on as the station's own capture hands them (`station.rig`)
            simulate_capture(cap, item.product, rig=rig, seed=seed, params=item.params, depth=False,
                             on_frame=keep_frame)
        entry["capture_s"] = round(time.perf_counter() - t0, 3)
        code = item.expected.get("archetype") if cfg.given_code else None
        report = process_capture(cap, root / "job", archetype=code)
    except Exception as exc:  # one product's failure is recorded, the run goes on
        entry["error"] = f"{type(exc).__name__}: {exc}"
        entry["traceback"] = traceback.format_exc(limit=6)
        entry["seconds"] = round(time.perf_counter() - t0, 3)
        entry["peak_mb"] = round(_peak_mb(), 1)
        return entry
    entry.update(ok=True, seconds=round(time.perf_counter() - t0, 3), peak_mb=round(_peak_mb(), 1),
                 catalogable=report.get("catalogable"), archetype=report.get("archetype"),
                 rotational=report.get("rotational"), confidence=report.get("confidence"),
                 needs_review=report.get("needs_review"), timings_s=report.get("timings_s"),
                 parameters=report.get("parameters"))
    entry.update(_score(item, report))
    val = report.get("validation") or {}
    if val:
        entry["deviation_mm"] = {k: val[f"{k}_mm"] for k in ("median", "mean", "p95", "max") if f"{k}_mm" in val}
    mesh = report.get("mesh") or {}
    truth = root / "capture" / "truth" / "mesh.ply"
    ref_faces = None
    if truth.is_file():
        import trimesh

        ref_faces = int(len(trimesh.load(truth, force="mesh").faces))
    ref_bytes = Path(item.product).stat().st_size if item.source == "real" else None
    entry["mesh"] = {"triangles": mesh.get("triangles"), "glb_bytes": mesh.get("bytes"),
                     "reference_triangles": ref_faces, "reference_bytes": ref_bytes}
    return entry


def _rate(entries: list[dict[str, Any]], key: str) -> dict[str, Any] | None:
    vals = [e[key] for e in entries if key in e]
    if not vals:
        return None
    return {"correct": int(sum(vals)), "of": len(vals), "rate": round(sum(vals) / len(vals), 4)}


def _med(vals: list[float]) -> float | None:
    return round(float(statistics.median(vals)), 4) if vals else None


def summarize(entries: list[dict[str, Any]]) -> dict[str, Any]:
    """The summary figures of bench.json, from the product entries alone."""
    out: dict[str, Any] = {}
    for source in ("synthetic", "real"):
        es = [e for e in entries if e["source"] == source]
        if not es:
            continue
        ok = [e for e in es if e["ok"]]
        dev = [e["deviation_mm"] for e in ok if e.get("deviation_mm")]
        errs = [v for e in ok for v in (e.get("param_abs_err_mm") or {}).values()]
        proc = [e["timings_s"]["total"] for e in ok if "total" in (e.get("timings_s") or {})]  # the stages alone
        s = {
            "products": len(es), "failed": len(es) - len(ok),
            "catalogable": _rate(ok, "catalogable_ok"), "archetype": _rate(ok, "code_ok"),
            "first_level": _rate(ok, "first_level_ok"), "family": _rate(ok, "family_ok"),
            "deviation_mm": {
                "median_of_medians": _med([d["median"] for d in dev if "median" in d]),
                "median_of_means": _med([d["mean"] for d in dev if "mean" in d]),
                "mean_of_means": round(float(np.mean([d["mean"] for d in dev])), 4) if dev else None,
                "worst_p95": round(max(d.get("p95", 0.0) for d in dev), 4) if dev else None,
            },
            "param_abs_err_mm": {"median": _med(errs), "p95": round(float(np.percentile(errs, 95)), 4) if errs else None,
                                 "count": len(errs)},
            "seconds_total": {"median": _med([e["seconds"] for e in ok]),
                              "max": max((e["seconds"] for e in ok), default=None)},
            "seconds_processing": {"median": _med(proc), "max": max(proc, default=None)},
            "stage_seconds_median": {st: _med([e["timings_s"][st] for e in ok if st in (e.get("timings_s") or {})])
                                     for st in ("reconstruct", "views", "classify", "measure", "model", "validate")},
            "peak_mb": max((e.get("peak_mb", 0.0) for e in es), default=None),
        }
        fams: dict[str, Any] = {}
        for e in ok:
            fam = (e["product"][:2] if source == "synthetic" else "/".join(e["expected"]["families"]) or "none")
            fams.setdefault(fam, []).append(e)
        s["per_family"] = {f: {"products": len(v), "archetype": _rate(v, "code_ok"), "family": _rate(v, "family_ok"),
                               "median_of_means_mm": _med([e["deviation_mm"]["mean"] for e in v if e.get("deviation_mm")])}
                           for f, v in sorted(fams.items())}
        out[source] = s
    return out


def run_bench(cfg: BenchConfig, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run every product of `plan(cfg)`; write bench.json and bench.md under ``cfg.out``."""
    from sim.rig import rig_preset

    cfg.out = Path(cfg.out)
    items = plan(cfg)
    try:
        rig = rig_preset(cfg.rig, cfg.width, cfg.height)
    except Exception as exc:
        raise BenchError(f"--rig {cfg.rig!r}: {exc}") from None
    cfg.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    entries = []
    for i, item in enumerate(items, 1):
        e = run_one(item, cfg, rig)
        dev = (e.get("deviation_mm") or {}).get("mean")
        log(f"[{i}/{len(items)}] {item.id}: " + (f"{e.get('archetype') or 'not catalogable'}, "
            f"mean deviation {dev if dev is not None else '-'} mm, {e['seconds']:.1f} s" if e["ok"] else f"FAILED {e['error']}"))
        entries.append(e)
    doc = {"version": 1, "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
           "wall_s": round(time.perf_counter() - t0, 2), "summary": summarize(entries), "products": entries}
    (cfg.out / "bench.json").write_text(json.dumps(doc, indent=2) + "\n")
    write_markdown(cfg.out, doc)
    return doc


# ---------------------------------------------------------------------------- bench.md
def _fmt_rate(r: dict[str, Any] | None) -> str:
    return "-" if not r else f"{r['correct']}/{r['of']} ({100 * r['rate']:.1f}%)"


def _plots(out: Path, doc: dict[str, Any]) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    made = {}
    syn = [e for e in doc["products"] if e["source"] == "synthetic" and e["ok"]]
    if syn:
        fams = ["01", "02", "03", "04", "05", "none"]
        m = np.zeros((5, 6), int)
        for e in syn:
            got = (e.get("archetype") or "none")[:2] if e.get("archetype") else "none"
            m[fams.index(e["product"][:2]), fams.index(got if got in fams else "none")] += 1
        fig, ax = plt.subplots(figsize=(4.6, 3.8), dpi=100)
        ax.imshow(m, cmap="Blues")
        for (r, c), v in np.ndenumerate(m):
            ax.text(c, r, str(v), ha="center", va="center", fontsize=8)
        ax.set_xticks(range(6), fams)
        ax.set_yticks(range(5), fams[:5])
        ax.set_xlabel("predicted family")
        ax.set_ylabel("true family")
        ax.set_title("synthetic products: macro family")
        fig.tight_layout()
        fig.savefig(fig_dir / "confusion.png")
        plt.close(fig)
        made["confusion"] = "figures/confusion.png"
    devs = [e["deviation_mm"]["mean"] for e in doc["products"] if e.get("deviation_mm")]
    if devs:
        fig, ax = plt.subplots(figsize=(4.6, 3.0), dpi=100)
        ax.hist(devs, bins=min(30, max(5, len(devs))), color="#4a7bb7")
        ax.axvline(PAPER["deviation_mm"], color="#c33", ls="--", label="paper: 1 mm")
        ax.set_xlabel("mean deviation, mm")
        ax.set_ylabel("products")
        ax.legend()
        fig.tight_layout()
        fig.savefig(fig_dir / "deviation_hist.png")
        plt.close(fig)
        made["hist"] = "figures/deviation_hist.png"
    return made


def write_markdown(out: Path, doc: dict[str, Any]) -> Path:
    figs = _plots(out, doc)
    lines = ["# Benchmark", "", f"Run of {len(doc['products'])} products in {doc['wall_s']:.0f} s "
             f"(config: `{json.dumps(doc['config'])}`).", ""]
    for source, s in doc["summary"].items():
        d, t, tp = s["deviation_mm"], s["seconds_total"], s.get("seconds_processing") or {}
        lines += [f"## {source} products", "", "| figure | value | paper |", "|---|---|---|",
                  f"| products (failed) | {s['products']} ({s['failed']}) | |",
                  f"| catalogable decision | {_fmt_rate(s['catalogable'])} | |",
                  f"| archetype (full code) | {_fmt_rate(s['archetype'])} | over 90% |",
                  f"| first level | {_fmt_rate(s['first_level'])} | 394/400 (04, 05) |",
                  f"| family | {_fmt_rate(s['family'])} | |",
                  f"| deviation, median of medians | {d['median_of_medians']} mm | under 1 mm |",
                  f"| deviation, median of means | {d['median_of_means']} mm | under 1 mm |",
                  f"| parameter error median / p95 | {s['param_abs_err_mm']['median']} / {s['param_abs_err_mm']['p95']} mm | |",
                  f"| seconds per product from the images, median (max) | {tp.get('median')} ({tp.get('max')}) | about 20 s |",
                  f"| seconds per product with the simulated capture's rendering, median (max) | {t['median']} ({t['max']}) | |",
                  f"| peak memory | {s['peak_mb']} MB | |", ""]
        lines += ["| family | products | archetype | family | median of means (mm) |", "|---|---|---|---|---|"]
        for f, v in s["per_family"].items():
            lines.append(f"| {f} | {v['products']} | {_fmt_rate(v['archetype'])} | {_fmt_rate(v['family'])} | {v['median_of_means_mm']} |")
        lines.append("")
    for key, title in (("confusion", "Macro family, synthetic"), ("hist", "Mean deviation per product")):
        if key in figs:
            lines += [f"## {title}", "", f"![{title}]({figs[key]})", ""]
    worst = sorted((e for e in doc["products"] if e.get("deviation_mm")), key=lambda e: -e["deviation_mm"]["mean"])[:5]
    if worst:
        lines += ["## Worst five", "", "| product | archetype | mean (mm) | p95 (mm) | deviation image |", "|---|---|---|---|---|"]
        for e in worst:
            img = Path(e["folder"]) / "job" / "validate" / "deviation.png"
            link = f"![{e['id']}]({img})" if (out / img).is_file() else "-"
            lines.append(f"| {e['id']} | {e.get('archetype')} | {e['deviation_mm']['mean']:.2f} | "
                         f"{e['deviation_mm'].get('p95', float('nan')):.2f} | {link} |")
        lines.append("")
    failed = [e for e in doc["products"] if not e["ok"]]
    if failed:
        lines += ["## Failures", ""] + [f"- {e['id']}: {e['error']}" for e in failed] + [""]
    p = out / "bench.md"
    p.write_text("\n".join(lines) + "\n")
    return p
