"""The candidate archetypes measured side by side: a process's pool of measurement workers
(spawned once, kept for later jobs), `measure_candidates` (every candidate, ``workers`` at a time,
one after the other where the workers cannot run) and `measure_candidates_pruned` (only the
candidates that a perfect fit could still make the choice)."""
from __future__ import annotations

import threading
from typing import Any

from pipeline.measure.candidate import get_archetype, measure_candidate
from pipeline.measure.choose import candidate_order, candidate_scores, fits_within_ranges, nested
from pipeline.measure.config import MeasureConfig
from pipeline.measure.errors import MeasureError
from pipeline.measure.silhouette import View


#: Candidate errors that leave the other candidates to be compared (anything else is a fault).
_CANDIDATE_ERRORS = (MeasureError, ValueError, ArithmeticError)


def _candidate_task(views: dict[str, View], code: str, p: float, cfg: MeasureConfig, rotational: bool | None):
    """`measure_candidate` in a worker process: ("ok", (doc, entry)) or ("error", message) for
    an archetype these views cannot be measured as (an exception object need not survive the
    trip back)."""
    try:
        return "ok", measure_candidate(views, code, p, cfg, rotational)
    except _CANDIDATE_ERRORS as exc:
        return "error", f"{type(exc).__name__}: {exc}"


_POOL: Any = None
_POOL_WORKERS = 0
_POOL_LOCK = threading.Lock()


def _worker_pool(workers: int):
    """The process's pool of measurement workers (started once, kept for later jobs: a worker
    takes about a second to import the stage). Spawned, not forked: the station's process runs
    threads."""
    global _POOL, _POOL_WORKERS
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with _POOL_LOCK:
        if _POOL is None or _POOL_WORKERS != workers:
            if _POOL is not None:
                _POOL.shutdown(wait=False, cancel_futures=True)
            _POOL = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
            _POOL_WORKERS = workers
        return _POOL


def _drop_pool(pool) -> None:
    global _POOL
    with _POOL_LOCK:
        if _POOL is pool:
            _POOL = None
    pool.shutdown(wait=False, cancel_futures=True)


def measure_candidates(views: dict[str, View], codes: list[str], probs: dict[str, float], cfg: MeasureConfig,
                       rotational: bool | None = None, warn=None) -> tuple[list, list]:
    """Every candidate archetype of ``codes`` measured (`measure_candidate`), ``cfg.workers`` at a
    time in worker processes, the largest fits first: (documents, entries for
    `choose_candidate`), in the order of ``codes``. A candidate these views cannot be measured
    as gets document None and an entry with its ``error``. When the workers cannot run (a
    worker that died, a system without processes), the rest are measured here, one after the
    other, and ``warn`` says so."""
    out: list = [None] * len(codes)
    if cfg.workers > 1 and len(codes) > 1:
        from concurrent.futures.process import BrokenProcessPool

        def size(code: str) -> int:
            try:
                return len(get_archetype(code).params)
            except Exception:  # noqa: BLE001 - an unknown code fails in its own task, as one after the other
                return 0

        # Largest first (the most parameters: the slowest fits), so that the two workers end together.
        order = sorted(range(len(codes)), key=lambda i: -size(codes[i]))
        pool = None
        try:
            pool = _worker_pool(min(cfg.workers, len(codes)))
            futs = {i: pool.submit(_candidate_task, views, codes[i], probs.get(codes[i], 0.0), cfg, rotational) for i in order}
            for i, fut in futs.items():
                out[i] = fut.result()  # a fault in a fit (not a worker's) is raised here, as in this process
        except (BrokenProcessPool, OSError) as exc:  # no processes, or a worker that died (BrokenProcessPool)
            if pool is not None:
                _drop_pool(pool)
            if warn is not None:
                warn(f"the candidates were measured one after the other: the measurement workers could not run ({type(exc).__name__}: {exc})")
    for i, c in enumerate(codes):
        if out[i] is None:
            out[i] = _candidate_task(views, c, probs.get(c, 0.0), cfg, rotational)
    docs, fits = [], []
    for c, (status, value) in zip(codes, out):
        if status == "ok":
            docs.append(value[0])
            fits.append(value[1])
        else:
            docs.append(None)
            fits.append({"archetype": c, "p": probs.get(c, 0.0), "error": value})
    return docs, fits


def measure_candidates_pruned(views: dict[str, View], codes: list[str], probs: dict[str, float], cfg: MeasureConfig,
                              rotational: bool | None = None, warn=None, measure_batch=None) -> tuple[list, list]:
    """`measure_candidates` that leaves out the candidates that cannot be chosen whatever their
    fit. The classifier's first candidates are measured first (``cfg.workers`` at a time); then
    a candidate is measured only while the highest score it could reach with a perfect fit
    (`pipeline.measure.choice.ChoiceModel.upper_bound`) is at least the best score among the
    candidates measured so far that fit within their ranges, or while it is a simpler archetype
    nested with the best one (Occam's rule could keep it). The choice is then the one measuring
    every candidate gives. A candidate left out gets an entry with ``skipped`` (its reason).
    Without the calibrated choice (or ``prune_candidates`` off) every candidate is measured.
    ``measure_batch(codes) -> (docs, entries)`` replaces `measure_candidates` (a replay of saved
    entries, say)."""
    from pipeline.measure.choice import load_choice

    if measure_batch is None:
        def measure_batch(batch: list[str]):
            return measure_candidates(views, batch, probs, cfg, rotational, warn)

    model = load_choice(cfg.choice_file) if cfg.choice == "calibrated" and cfg.prune_candidates else None
    if model is None or len(codes) < 2:
        return measure_batch(codes)

    def n_params(c: str) -> int:
        try:
            return len(get_archetype(c).params)
        except Exception:  # noqa: BLE001 - an unknown code fails in its own measurement
            return 0

    docs: list = [None] * len(codes)
    fits: list = [None] * len(codes)
    pending = list(range(len(codes)))
    step = max(1, cfg.workers)
    batch = pending[:step]
    while batch:
        d, f = measure_batch([codes[i] for i in batch])
        for j, i in enumerate(batch):
            docs[i], fits[i] = d[j], f[j]
        pending = [i for i in pending if i not in batch]
        if not pending:
            break
        now = [f if f is not None else {"archetype": codes[i], "p": probs.get(codes[i], 0.0), "skipped": "not yet"}
               for i, f in enumerate(fits)]
        scores = candidate_scores(now, cfg)
        fitting = fits_within_ranges(now, scores, cfg) if cfg.range_rule else list(scores)
        if fitting:
            bar = max(scores[i] for i in fitting)
            best = candidate_order(now, cfg)[0]
            keep = []
            for i in pending:
                ub = model.upper_bound(probs.get(codes[i], 0.0), i == 0, n_params(codes[i]))
                if ub >= bar or (nested(codes[i], codes[best]) and n_params(codes[i]) < n_params(codes[best])):
                    keep.append(i)
                else:
                    fits[i] = {"archetype": codes[i], "p": probs.get(codes[i], 0.0), "upper_bound": round(ub, 4),
                               "skipped": f"not measured: its best possible score {ub:.2f} is under the {bar:.2f} of a "
                                          "candidate that fits within its ranges"}
            pending = keep
        batch = pending[:step]
    return docs, fits
