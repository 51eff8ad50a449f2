"""Refinement: least squares over the archetype's parameters, comparing the model's own
orthographic silhouettes (`pipeline.measure.outlines`) with the measured half-profiles.

The fit is not bounded by the catalog's ranges (a value outside them is reported by the
caller, not clamped): only by physical limits (positive sizes).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
from scipy.optimize import least_squares

from pipeline.measure.outlines import (
    make_shape, outline_polylines, polygon_radial, right_chain, ring_polygons, row_mean_half, support_outline,
)
from pipeline.measure.silhouette import Profile

#: Weight of the height residual against one profile row.
HEIGHT_WEIGHT = 8.0
#: Most rows per view used by the fit (every k-th row beyond it).
MAX_ROWS = 300
#: Inflation of the least-squares standard errors for the correlation of neighbouring rows.
ROW_CORRELATION = 2.0
#: Robust loss scale, mm: rows farther off than this (corners, steps) count less.
LOSS_SCALE_MM = 0.15


@dataclass
class FitResult:
    params: dict[str, float]
    free: list[str]
    rms_mm: float            # RMS of the front/side profile residual
    p95_mm: float
    max_mm: float
    uncertainty: dict[str, float]
    nfev: int
    success: bool
    message: str


def _rows(P: Profile, max_rows: int = MAX_ROWS) -> tuple[np.ndarray, np.ndarray, float]:
    """Rows grouped in bins of k consecutive rows (at most ``max_rows`` bins): (bin centre z,
    mean half-size, bin height mm). The model is averaged over the same bins, so no row's
    information is dropped."""
    k = max(1, int(np.ceil(len(P.z) / max_rows)))
    m = len(P.z) // k * k
    z = P.z[:m].reshape(-1, k).mean(axis=1)
    h = P.half[:m].reshape(-1, k).mean(axis=1)
    return z, h, k * P.mm_per_px


def profile_residual(arch, params: Mapping[str, float], F: Profile, S: Profile, rotational: bool,
                     front_rows=None, side_rows=None) -> np.ndarray:
    """Model minus measured half-sizes on the front and side rows, and the height residual."""
    zf, hf, bf = front_rows if front_rows is not None else (F.z, F.half, F.mm_per_px)
    zs, hs, bs = side_rows if side_rows is not None else (S.z, S.half, S.mm_per_px)
    shape = make_shape(arch, params, rotational)
    fp, sp, closed = outline_polylines(shape)
    if closed:
        fp = right_chain(fp)
    rf = row_mean_half(fp, zf, bf) - hf
    rs = row_mean_half(sp, zs, bs) - hs
    zmax = float(fp[:, 1].max())
    return np.concatenate([rf, rs, [HEIGHT_WEIGHT * (zmax - F.z_top)]])


def _robust_cost(r: np.ndarray) -> float:
    z = (np.asarray(r) / LOSS_SCALE_MM) ** 2
    return float(np.sum(2 * (np.sqrt(1 + z) - 1)))


def refine(arch, start: Mapping[str, float], free: list[str], F: Profile, S: Profile,
           rotational: bool = False, max_nfev: int = 60) -> FitResult:
    """Least-squares fit of the parameters ``free`` (others held at ``start``)."""
    fr, sr = _rows(F), _rows(S)
    base = dict(start)
    n_res = len(fr[0]) + len(sr[0]) + 1
    x0 = np.array([base[k] for k in free], float)
    schema = {p.name: p for p in arch.params}
    lo = np.array([max(0.05, 0.3 * schema[k].min) for k in free])
    hi = np.array([2.0 * schema[k].max for k in free])
    x0 = np.clip(x0, lo + 1e-6, hi - 1e-6)

    def fun(x):
        p = dict(base)
        p.update(zip(free, map(float, x)))
        try:
            return profile_residual(arch, p, F, S, rotational, fr, sr)
        except Exception:  # geometry the builder refuses (stations out of order): far off
            return np.full(n_res, 50.0)

    if free:
        res = least_squares(fun, x0, bounds=(lo, hi), method="trf", loss="soft_l1", f_scale=LOSS_SCALE_MM,
                            diff_step=0.02 / np.maximum(np.abs(x0), 1.0), x_scale=np.maximum(np.abs(x0), 1.0) * 0.05, max_nfev=max_nfev)
        x, nfev, ok, msg, J = res.x, res.nfev, bool(res.success), str(res.message), res.jac
        r0 = fun(x0)
        if _robust_cost(r0) < _robust_cost(res.fun):
            # the fit wandered off (a step into geometry the builder refuses, say): keep the start
            # and take the Jacobian there for the uncertainty
            from scipy.optimize._numdiff import approx_derivative

            x, msg = x0, msg + "; the start fitted better and was kept"
            J = approx_derivative(fun, x0, rel_step=0.02 / np.maximum(np.abs(x0), 1.0), f0=r0, bounds=(lo, hi))
    else:
        x, nfev, ok, msg, J = x0, 0, True, "nothing to fit", np.zeros((n_res, 0))
    params = dict(base)
    params.update(zip(free, map(float, x)))
    r = fun(x)[:-1]
    rms = float(np.sqrt(np.mean(r**2)))
    unc = {}
    if free:
        q = F.mm_per_px / np.sqrt(12.0)  # quantisation of one edge
        try:
            cov = np.linalg.pinv(J.T @ J) * max(rms, q) ** 2
            # neighbouring rows share their edge quantisation (an edge moves one pixel over many
            # rows): about a quarter of the rows are independent
            d = np.sqrt(np.clip(np.diag(cov), 0, None)) * ROW_CORRELATION
        except np.linalg.LinAlgError:
            d = np.full(len(free), np.inf)
        unc = {k: float(np.hypot(v, q)) for k, v in zip(free, d)}
    a = np.abs(r)
    return FitResult(params, list(free), rms, float(np.percentile(a, 95)), float(a.max()), unc, int(nfev), ok, msg)


ONE_PARAMETER_GRID = 9  # values across a section parameter's catalog range tried before its least squares


def _refine_one(arch, params: Mapping[str, float], name: str, x0: float, residual, n_res: int,
                floor_mm: float, correlation: float = 1.0) -> tuple[float, float, float]:
    """Least squares over the one parameter ``name`` (the others held at ``params``):
    ``residual(shape)`` of the archetype's shape, ``n_res`` values. (value, RMS residual mm,
    uncertainty: the standard error at an RMS no smaller than ``floor_mm``, times
    ``correlation``)."""
    base = dict(params)
    P = {p.name: p for p in arch.params}[name]
    lo, hi = P.min * 0.5 if P.min > 0 else 0.0, P.max * 1.5

    def fun(x):
        p = dict(base)
        p[name] = float(x[0])
        try:
            r = residual(make_shape(arch, p, False))
        except Exception:
            r = None
        return np.full(n_res, 50.0) if r is None else r

    x0 = float(np.clip(x0, lo + 1e-6, hi - 1e-6))
    # start from the best of the catalog range's grid as well: a thin section's residual has flat
    # stretches (a 128 x 20 mm ellipse, squareness 2.1, fitted from 3 ended at 1.08 on one)
    grid = [x0] + [float(x) for x in np.linspace(max(P.min, lo + 1e-6), min(P.max, hi - 1e-6), ONE_PARAMETER_GRID)]
    x0 = min(grid, key=lambda x: float(np.sum(fun([x]) ** 2)))
    res = least_squares(fun, [x0], bounds=([lo], [hi]), loss="soft_l1", f_scale=LOSS_SCALE_MM, diff_step=1e-3, max_nfev=40)
    r = fun(res.x)
    rms = float(np.sqrt(np.mean(r**2)))
    try:
        u = float(np.sqrt(np.linalg.pinv(res.jac.T @ res.jac)[0, 0]) * max(rms, floor_mm) * correlation)
    except np.linalg.LinAlgError:
        u = float("inf")
    return float(res.x[0]), rms, u


def refine_top(arch, params: Mapping[str, float], name: str, radial: np.ndarray, angles: np.ndarray,
               x0: float) -> tuple[float, float, float]:
    """Fit one section-shape parameter (squareness, corner radius) to the top outline radius
    along ``angles``; (value, RMS residual mm, uncertainty)."""
    return _refine_one(arch, params, name, x0, lambda shape: polygon_radial(ring_polygons(shape), angles) - radial,
                       len(angles), 0.05)


def refine_diagonal(arch, params: Mapping[str, float], name: str, D: Profile, direction: np.ndarray,
                    x0: float) -> tuple[float, float, float]:
    """Fit one section-shape parameter (a linear bottle's squareness) to the half-profile ``D``
    of a diagonal view looking across ``direction`` (unit XY): the model's ring extents along
    that direction against the measured half-size row by row. (value, RMS residual mm,
    uncertainty). Unlike the top outline, which only shows the widest sections, every height
    of the body contributes."""
    zd, hd, bd = _rows(D)

    def residual(shape):
        poly = support_outline(shape, direction)
        return None if poly is None else row_mean_half(poly, zd, bd) - hd

    return _refine_one(arch, params, name, x0, residual, len(zd), D.mm_per_px / np.sqrt(12.0), ROW_CORRELATION)
