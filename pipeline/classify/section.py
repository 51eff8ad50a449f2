"""The section cue: is the outline seen from above a superellipse or a (rounded) rectangle?

A one-profile bottle (040101..040103: a superellipse of exponent 2 to 5, extruded) and a box
(0201: a rectangle, sharp or with rounded vertical edges) can differ by less than a millimetre
round the corners (`benchmarks/section_ambiguity.py`: median 0.86 mm), under one pixel of the
networks' 96-pixel input. The views stage's top silhouette (0.2 mm per pixel) still holds the
difference, so this fits it twice and compares:

- the outline's support function h(theta) (the largest extent of the silhouette along each of
  `DIRECTIONS` directions, pixels) from the silhouette's boundary (sub-pixel: the level 0.5 of
  the mask);
- a product that leans on the plate (the views' vertical is the plate normal) shows from above
  its section swept along a segment (its lean x its height), and the support function of a
  convex section S swept along a segment d is h_S(theta) + max(0, d . u(theta)); the odd part of
  that sum is a shift, the width function h(theta) + h(theta + pi) = 2 h_S(theta) + |d . u(theta)|
  is the section's own plus the lean's;
- so the width function is fitted by least squares once with S a superellipse (half sizes a, b,
  exponent 2..5: every one-profile bottle) and once with S a rectangle with corner radius
  0..min(a, b) (every box; 0 is the sharp box), d free in both;
- the cue's features (`features`): the two fits' RMS residuals (pixels) and the fitted corner
  radius as a share of the smaller half size; both fits may turn the section a little against
  the product frame (a lean turns the footprint's principal axes, which set the yaw).

`SectionCue` turns the features into probabilities of the three kinds of section (superellipse,
rounded rectangle, sharp rectangle) with a multinomial logistic model (the manifest's ``section``
record) fitted offline by `training.section_fit.calibrate` on products of its own data seed
(`station train`: the training seed + 2), their outlines roughened (`training.section_fit.augment`);
`runtime.Cascade.decide` multiplies them into the first-level
probabilities of 0401 against 0201 and the second-level ones of 0201 (rounded 02 against the
sharp 01, 03, 04), as a second expert beside the networks.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

DIRECTIONS = 360          # directions of the support function over the full turn
MM_PER_PX = 0.2           # the views stage's default scale: the cue's pixels (calibrated at it)
SE_EXPONENTS = (2.0, 5.0)  # the one-profile linear bottles' squareness range (catalog)
KINDS = ("superellipse", "rounded", "sharp")
# the first-level classes and the second level the cue speaks for
BOTTLE_FIRST_LEVEL = "0401"
BOX_FIRST_LEVEL = "0201"
ROUNDED_SECOND_LEVEL = "02"  # 020102, the rounded-edge box; the other 0201 codes are sharp-cornered
FEATURES = ("log_rms_superellipse", "log_rms_rounded", "corner_share")
RMS_FLOOR = 0.05  # px added before the logarithm: a fit cannot be better than the pixel grid
MAX_TURN = 0.3    # radians the fitted section may turn against the product frame
SIZE_RANGE = (0.5, 1.05)  # fitted half sizes against the outline's half widths along the axes
PROBE_STEPS = 10  # least-squares steps from each start before the best start is run to convergence
MIN_MASS = 0.02   # joint first-level probability of 0401 and 0201 from which the cue is consulted

_TH = np.linspace(0.0, 2 * np.pi, DIRECTIONS, endpoint=False)
_U = np.stack([np.cos(_TH), np.sin(_TH)], 1)
_HALF = DIRECTIONS // 2


def support_function(top: np.ndarray, mm_per_px: float = MM_PER_PX) -> np.ndarray:
    """(DIRECTIONS,) support function of a top-view silhouette (bool, or the covered share of each
    pixel) of `mm_per_px`, in pixels of MM_PER_PX, in the product frame's axes (x right, y up the
    image's rows reversed)."""
    import cv2
    from skimage.measure import find_contours

    m = np.pad(np.asarray(top, np.float32), 1)
    if not (m > 0.5).any():
        raise ValueError("the top silhouette is empty: no outline to fit")
    pts = np.vstack(find_contours(m, 0.5)) - 1.0  # (row, col)
    xy = np.stack([pts[:, 1], -pts[:, 0]], 1).astype(np.float32)
    hull = cv2.convexHull(xy).reshape(-1, 2).astype(np.float64)
    return (hull @ _U.T).max(axis=0) * (float(mm_per_px) / MM_PER_PX)


def _se_width(x: np.ndarray, th: np.ndarray, jac: bool = False):
    """Width function 2 h(theta - phi) of the superellipse (a, b, n) of parameters x (the six of
    `fit_width`); with `jac`, its (len(th), 6) derivatives too (the lean's columns zero)."""
    a, b, n, _, _, phi = x
    q = n / (n - 1.0)
    c, s = np.cos(th - phi), np.sin(th - phi)
    ac, as_ = np.abs(c), np.abs(s)
    A, B = np.maximum(a * ac, 1e-12), np.maximum(b * as_, 1e-12)
    Aq, Bq = A ** q, B ** q
    G = Aq + Bq
    W = 2.0 * G ** (1.0 / q)
    if not jac:
        return W
    k = 2.0 * G ** (1.0 / q - 1.0)
    J = np.zeros((len(th), 6))
    J[:, 0] = k * Aq / A * ac
    J[:, 1] = k * Bq / B * as_
    dq = -1.0 / (n - 1.0) ** 2
    J[:, 2] = W * (-np.log(G) / q ** 2 + (Aq * np.log(A) + Bq * np.log(B)) / (q * G)) * dq
    dA = -a * s * np.sign(c)   # dA / dpsi, psi = theta - phi
    dB = b * c * np.sign(s)
    J[:, 5] = -k * (Aq / A * dA + Bq / B * dB)
    return W, J


def _rr_width(x: np.ndarray, th: np.ndarray, jac: bool = False):
    """Width function of the rounded rectangle (a, b, corner share) of parameters x (as
    `_se_width`)."""
    a, b, share, _, _, phi = x
    c, s = np.cos(th - phi), np.sin(th - phi)
    ac, as_ = np.abs(c), np.abs(s)
    m = min(a, b)
    r = share * m
    rest = 1.0 - ac - as_
    W = 2.0 * (a * ac + b * as_ + r * rest)
    if not jac:
        return W
    J = np.zeros((len(th), 6))
    J[:, 0] = 2.0 * (ac + (share * rest if a <= b else 0.0))
    J[:, 1] = 2.0 * (as_ + (share * rest if b < a else 0.0))
    J[:, 2] = 2.0 * m * rest
    dac, das = -s * np.sign(c), c * np.sign(s)  # d|cos psi| / dpsi, d|sin psi| / dpsi
    J[:, 5] = -2.0 * ((a - r) * dac + (b - r) * das)
    return W, J


def _sigmoid(u: float) -> float:
    return float(0.5 * (1.0 + np.tanh(0.5 * u)))


def fit_width(h: np.ndarray, kind: str) -> tuple[float, np.ndarray]:
    """(RMS residual, parameters (a, b, shape, dx, dy, phi)) of the width function of support
    function `h` fitted with a swept superellipse (`kind` 'superellipse', shape = exponent in
    SE_EXPONENTS) or a swept rounded rectangle ('rounded', shape = corner radius over the
    smaller half size, 0..1), its axes turned by phi (at most MAX_TURN radians; a lean turns the
    footprint's principal axes, which set the product frame's yaw, away from the section's own
    by a few degrees). Levenberg-Marquardt (MINPACK) with analytic derivatives, the bounded
    parameters through a logistic and a tanh, from a few starts (two shapes, four leans), each run
    a few steps, the best of them then run to convergence."""
    from scipy.optimize import least_squares

    h = np.asarray(h, np.float64)
    w = h[:_HALF] + h[_HALF:]
    th = _TH[:_HALF]
    ct, st = np.cos(th), np.sin(th)
    a0, b0 = w[0] / 2, w[_HALF // 2] / 2
    if kind == "superellipse":
        shape = _se_width
        lo_s, hi_s, inits = SE_EXPONENTS[0], SE_EXPONENTS[1], (2.5, 4.0)
    elif kind == "rounded":
        shape = _rr_width
        lo_s, hi_s, inits = 0.0, 1.0, (0.05, 0.4)
    else:
        raise ValueError(f"kind must be 'superellipse' or 'rounded', got {kind!r}")
    span = hi_s - lo_s

    # half sizes between SIZE_RANGE x the measured half widths (which the lean can only have widened)
    size0, size_span = np.array([a0, b0]) * SIZE_RANGE[0], np.array([a0, b0]) * (SIZE_RANGE[1] - SIZE_RANGE[0])

    def params(z: np.ndarray) -> np.ndarray:
        return np.array([size0[0] + size_span[0] * _sigmoid(z[0]), size0[1] + size_span[1] * _sigmoid(z[1]),
                         lo_s + span * _sigmoid(z[2]), z[3], z[4], MAX_TURN * np.tanh(z[5])])

    def resid(z: np.ndarray) -> np.ndarray:
        x = params(z)
        return shape(x, th) + np.abs(x[3] * ct + x[4] * st) - w

    def jac(z: np.ndarray) -> np.ndarray:
        x = params(z)
        _, J = shape(x, th, True)
        sg = np.sign(x[3] * ct + x[4] * st)
        J[:, 3], J[:, 4] = sg * ct, sg * st
        for i, sp in ((0, size_span[0]), (1, size_span[1]), (2, span)):
            sig = _sigmoid(z[i])
            J[:, i] *= sp * sig * (1.0 - sig)
        J[:, 5] *= MAX_TURN * (1.0 - np.tanh(z[5]) ** 2)
        return J

    def logit(v: float, lo: float, sp: float) -> float:
        t = min(max((v - lo) / sp, 1e-6), 1 - 1e-6)
        return float(np.log(t / (1 - t)))

    lean = 0.1 * min(a0, b0)
    runs = []
    for k0 in inits:
        for d0 in ((lean, 0.0), (lean, lean), (lean, -lean), (0.0, lean)):
            z0 = np.array([logit(a0 * 0.98, size0[0], size_span[0]), logit(b0 * 0.98, size0[1], size_span[1]),
                           logit(k0, lo_s, span), *d0, 0.0])
            runs.append(least_squares(resid, z0, jac=jac, method="lm", max_nfev=PROBE_STEPS))
    best = min(runs, key=lambda r: r.cost)
    best = least_squares(resid, best.x, jac=jac, method="lm", max_nfev=200)
    return float(np.sqrt(np.mean(best.fun ** 2))), params(best.x)


def features(h: np.ndarray) -> np.ndarray:
    """(3,) float32 cue features of a support function (`support_function` of a top silhouette at
    the views' scale): log(RMS + RMS_FLOOR) of the superellipse fit and of the rounded-rectangle
    fit (pixels), the fitted corner radius over the smaller half size."""
    e_se, _ = fit_width(h, "superellipse")
    e_rr, x = fit_width(h, "rounded")
    return np.array([np.log(e_se + RMS_FLOOR), np.log(e_rr + RMS_FLOOR), x[2]], np.float32)


@dataclass
class SectionCue:
    """A multinomial logistic model over `KINDS` on the standardised features (manifest entry
    ``section``: weights (3 x 4, the last column the bias), the features' mean and scale)."""

    weights: np.ndarray
    mean: np.ndarray
    scale: np.ndarray

    @classmethod
    def from_manifest(cls, rec: dict[str, Any]) -> "SectionCue":
        w = np.asarray(rec["weights"], np.float64)
        if w.shape != (len(KINDS), len(FEATURES) + 1) or list(rec.get("kinds", KINDS)) != list(KINDS):
            raise ValueError(f"the section cue's weights are {w.shape}, expected {len(KINDS)} x {len(FEATURES) + 1} "
                             f"over kinds {KINDS}")
        return cls(w, np.asarray(rec["mean"], np.float64), np.asarray(rec["scale"], np.float64))

    def probabilities(self, feats: np.ndarray) -> np.ndarray:
        """(3,) P(kind | features) with equal priors (the calibration set is balanced)."""
        z = (np.asarray(feats, np.float64) - self.mean) / self.scale
        lg = self.weights[:, :-1] @ z + self.weights[:, -1]
        e = np.exp(lg - lg.max())
        return e / e.sum()


def fuse(p_fl: np.ndarray, fl_classes: list[str], cond_box: np.ndarray, sl_classes: list[str],
         q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The networks' first-level probabilities and the 0201 second-level conditionals with the cue's
    kind probabilities `q` multiplied in (a product of experts): 0401 against 0201 keep their
    joint mass; within 0201 the rounded-edge box against the sharp-cornered ones."""
    p = np.array(p_fl, np.float64, copy=True)
    cb = np.array(cond_box, np.float64, copy=True)
    qe, qr, qs = (float(max(x, 1e-9)) for x in q)
    rounded = np.array([c == ROUNDED_SECOND_LEVEL for c in sl_classes])
    like_box = float(cb[rounded].sum() * qr + cb[~rounded].sum() * qs)
    if like_box > 0:
        cb = np.where(rounded, cb * qr, cb * qs) / like_box
    ib, ix = fl_classes.index(BOTTLE_FIRST_LEVEL), fl_classes.index(BOX_FIRST_LEVEL)
    mass = p[ib] + p[ix]
    if mass > 0:
        lb, lx = p[ib] * qe, p[ix] * max(like_box, 1e-12)
        p[ib], p[ix] = mass * lb / (lb + lx), mass * lx / (lb + lx)
    return p, cb
