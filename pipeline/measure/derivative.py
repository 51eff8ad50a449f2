"""The derivative analysis of the paper's section 3.4: slope changes of a half-profile walking up
from the base, and the reads around them (where a condition first holds walking up or down, a
primitive's size at its end), with `Initial`, the first values and where each came from."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.measure.silhouette import Profile


@dataclass
class Initial:
    """First values (mm) and where each came from."""

    values: dict[str, float] = field(default_factory=dict)
    trace: dict[str, dict] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def set(self, name: str, value: float, view: str, feature: str, z: float | None = None) -> None:
        self.values[name] = float(value)
        t = {"view": view, "feature": feature}
        if z is not None:
            t["z_mm"] = round(float(z), 3)
        self.trace[name] = t


# ------------------------------------------------------------------ derivative analysis

def slopes(prof: Profile, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(z, slope below, slope above) at each row: dhalf/dz over `step` rows on either side."""
    h, z = prof.half, prof.z
    n = len(z)
    i = np.arange(n)
    lo = np.clip(i - step, 0, n - 1)
    hi = np.clip(i + step, 0, n - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        sb = np.where(i > lo, (h[i] - h[lo]) / (z[i] - z[lo]), 0.0)
        sa = np.where(hi > i, (h[hi] - h[i]) / (z[hi] - z[i]), 0.0)
    return z, np.nan_to_num(sb), np.nan_to_num(sa)


def slope_changes(prof: Profile, step: int, z_lo: float = -np.inf, z_hi: float = np.inf,
                  thresh: float = 0.08) -> list[tuple[float, float]]:
    """Slope changes walking up from the base: (z, |change of slope|) at the local maxima of
    the change above `thresh`, at least `step` rows apart, within [z_lo, z_hi]."""
    z, sb, sa = slopes(prof, step)
    c = np.abs(np.clip(sa, -20, 20) - np.clip(sb, -20, 20))
    c[:step] = 0
    c[len(c) - step:] = 0
    out = []
    order = np.argsort(-c)
    taken = np.zeros(len(c), bool)
    for i in order:
        if c[i] < thresh:
            break
        if taken[max(0, i - step):i + step + 1].any():
            continue
        taken[i] = True
        if z_lo <= z[i] <= z_hi:
            out.append((float(z[i]), float(c[i])))
    return sorted(out)


def combined_changes(F: Profile, S: Profile, step: int, z_lo: float, z_hi: float, thresh: float = 0.06):
    """Slope changes seen in either the front or the side profile, merged (within `step` rows)."""
    cand = slope_changes(F, step, z_lo, z_hi, thresh) + slope_changes(S, step, z_lo, z_hi, thresh)
    cand.sort(key=lambda t: -t[1])
    out: list[tuple[float, float]] = []
    tol = step * F.mm_per_px * 1.5
    for z, c in cand:
        for k, (z2, c2) in enumerate(out):
            if abs(z - z2) < tol:
                out[k] = (z2, c2 + c)
                break
        else:
            out.append((z, c))
    return out


def walk_down_until(prof: Profile, z_from: float, cond) -> float | None:
    """Highest z below `z_from` where cond(half) holds (walking down from z_from)."""
    sel = np.flatnonzero(prof.z < z_from)[::-1]
    for i in sel:
        if cond(prof.half[i]):
            return float(prof.z[i])
    return None


def walk_up_until(prof: Profile, z_from: float, cond) -> float | None:
    sel = np.flatnonzero(prof.z > z_from)
    for i in sel:
        if cond(prof.half[i]):
            return float(prof.z[i])
    return None


def end_value(prof: Profile, z0: float, z1: float, at: float) -> float:
    """Half-size at `at` from a straight line fitted over [z0, z1] (reads a primitive's size
    at its end, where the corner rows of the silhouette are unreliable)."""
    sel = (prof.z >= min(z0, z1)) & (prof.z <= max(z0, z1))
    if sel.sum() < 3:
        return float(prof.at(at))
    k, b = np.polyfit(prof.z[sel], prof.half[sel], 1)
    return float(k * at + b)
