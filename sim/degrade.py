"""Degradations that real captures have. Every one is an option of :class:`Degradations`;
only sensor noise is on by default.

* **sensor noise** (``noise``, default on): photon shot noise plus read noise, per pixel and
  channel: sigma^2 = ``read_noise``^2 + ``shot_gain`` * I, I in 8-bit levels.
* **blur** (``blur_sigma`` px, default 0): slight defocus, a Gaussian of that sigma.
* **exposure variation** (``exposure_jitter``, default 0): each view's exposure is scaled by
  exp(N(0, jitter)) in linear light, as an auto-exposure or flicker would.
* **off calibration** (``off_calibration_deg``, ``off_calibration_mm``, default 0): the
  cameras listed in ``off_calibration_cameras`` (all when empty) have moved since calibration:
  images are rendered from a pose rotated by that many degrees about a random axis and shifted
  by that many mm in a random direction, while ``rig.json`` keeps the calibrated pose
  (``truth/truth.json`` records the real ones). For testing the SfM path.
* **missing camera** (``missing_cameras``): those cameras deliver no images; their views are
  left out of ``images/``, ``rig.json`` ``views`` and COLMAP, and ``capture.json`` warns.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Sequence

import numpy as np

from sim.errors import SimError


@dataclass(frozen=True)
class Degradations:
    noise: bool = True
    """Sensor noise (shot + read) on every image."""
    read_noise: float = 1.0
    """Read-noise sigma, 8-bit levels."""
    shot_gain: float = 0.04
    """Shot-noise variance per 8-bit level of signal."""
    blur_sigma: float = 0.0
    """Gaussian blur sigma in pixels (0: sharp)."""
    exposure_jitter: float = 0.0
    """Standard deviation of the log exposure gain per view (0: every view exposed alike)."""
    off_calibration_deg: float = 0.0
    """Rotation of the real camera pose away from its calibration, degrees."""
    off_calibration_mm: float = 0.0
    """Shift of the real camera centre away from its calibration, mm."""
    off_calibration_cameras: tuple[str, ...] = ()
    """Cameras that are off calibration (empty: every camera, when a magnitude is set)."""
    missing_cameras: tuple[str, ...] = field(default_factory=tuple)
    """Cameras that deliver no images."""

    def __post_init__(self) -> None:
        for name in ("read_noise", "shot_gain", "blur_sigma", "exposure_jitter",
                     "off_calibration_deg", "off_calibration_mm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise SimError(f"degradation '{name}' must be a finite number >= 0, got {v!r}")

    def to_json(self) -> dict:
        d = asdict(self)
        d["off_calibration_cameras"] = list(self.off_calibration_cameras)
        d["missing_cameras"] = list(self.missing_cameras)
        return d

    @property
    def off_calibration(self) -> bool:
        return self.off_calibration_deg > 0 or self.off_calibration_mm > 0


def exposure_gain(deg: Degradations, noise_seed: int) -> float:
    """The relative exposure (1.0 = nominal) of the view rendered with ``noise_seed``."""
    if deg.exposure_jitter <= 0:
        return 1.0
    rng = np.random.default_rng([noise_seed, 1])
    return float(math.exp(rng.normal(0.0, deg.exposure_jitter)))


def apply_sensor(image: np.ndarray, deg: Degradations, noise_seed: int) -> np.ndarray:
    """The 8-bit image a sensor delivers from the rendered ``image`` ((h, w, 3) uint8, sRGB):
    exposure gain, blur, then noise, all deterministic for ``noise_seed``."""
    import cv2

    gain = exposure_gain(deg, noise_seed)
    if gain == 1.0 and deg.blur_sigma <= 0:
        if not deg.noise:
            return image
        # the default path, in cv2 for speed: sigma per level from a table, one rounding add
        lut = np.sqrt(np.float32(deg.read_noise ** 2) + np.float32(deg.shot_gain) * np.arange(256, dtype=np.float32))
        sigma = cv2.LUT(np.ascontiguousarray(image), lut.reshape(1, 256))
        noise = cv2.multiply(sigma, unit_noise(image.shape, noise_seed))
        return cv2.add(noise, image, dtype=cv2.CV_8U)
    img = image.astype(np.float32)
    if gain != 1.0:
        img *= np.float32(gain ** (1.0 / 2.2))  # sRGB-encoded values scale by gain^(1/gamma)
    if deg.blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), deg.blur_sigma, borderType=cv2.BORDER_REFLECT)
    if deg.noise:
        sigma = np.sqrt(np.float32(deg.read_noise ** 2) + np.float32(deg.shot_gain) * np.clip(img, 0, 255))
        img += sigma * unit_noise(img.shape, noise_seed)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


_NOISE_LEN = 1 << 23
_noise_table: np.ndarray | None = None


def unit_noise(shape: tuple[int, ...], noise_seed: int) -> np.ndarray:
    """Standard normal float32 samples of ``shape``, deterministic for ``noise_seed``: a window
    at a seeded offset into one fixed table of normal samples (drawing millions of fresh samples
    per image would cost more than rendering it), fresh samples where the table is too short."""
    global _noise_table
    n = int(np.prod(shape))
    rng = np.random.default_rng([noise_seed, 2])
    if n > _NOISE_LEN // 2:
        return rng.standard_normal(shape, dtype=np.float32)
    if _noise_table is None:
        _noise_table = np.random.default_rng(0x5E15).standard_normal(_NOISE_LEN, dtype=np.float32)
    start = int(rng.integers(0, _NOISE_LEN - n))
    return _noise_table[start:start + n].reshape(shape)


def pose_offset(deg: Degradations, camera_id: str, capture_seed: int, camera_index: int) -> tuple[np.ndarray, np.ndarray]:
    """The real camera's deviation from its calibration: a rotation ``dR`` (3, 3) applied in
    the camera frame and a shift ``dc`` (3,) of its centre, mm, rig frame. Identity and zero
    unless ``camera_id`` is off calibration."""
    if not deg.off_calibration or (deg.off_calibration_cameras and camera_id not in deg.off_calibration_cameras):
        return np.eye(3), np.zeros(3)
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng([capture_seed, camera_index, 7])
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    shift = rng.normal(size=3)
    shift /= np.linalg.norm(shift)
    dR = Rotation.from_rotvec(axis * math.radians(deg.off_calibration_deg)).as_matrix()
    return dR, shift * deg.off_calibration_mm


def validate_cameras(deg: Degradations, camera_ids: Sequence[str]) -> None:
    known = set(camera_ids)
    for name in ("off_calibration_cameras", "missing_cameras"):
        bad = [c for c in getattr(deg, name) if c not in known]
        if bad:
            raise SimError(f"degradation '{name}' names unknown camera(s) {bad}; the rig has "
                           f"{camera_ids[0]}..{camera_ids[-1]}")
