"""The texture stage's images: texture.png (sRGB) and coverage.png (the textured files:
`pipeline.texture.exports` and `usd`)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipeline.texture.errors import TextureError


def srgb8(linear: np.ndarray) -> np.ndarray:
    """(..., 3) linear RGB in [0, 1] -> uint8 sRGB."""
    x = np.clip(np.asarray(linear, np.float32), 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.clip(np.rint(s * 255.0), 0, 255).astype(np.uint8)


def texture_image(linear: np.ndarray, size: int) -> np.ndarray:
    """(size, size, 3) uint8 sRGB of a baked (S, S, 3) linear texture, resized where S differs."""
    img = srgb8(linear)
    if img.shape[0] != size:
        interp = cv2.INTER_CUBIC if size > img.shape[0] else cv2.INTER_AREA
        img = cv2.resize(img, (size, size), interpolation=interp)
    return img


def write_png(path: Path, image: np.ndarray) -> None:
    """An RGB (or grey) uint8 image as PNG; `TextureError` where it cannot be written."""
    data = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    if not cv2.imwrite(str(path), data, [cv2.IMWRITE_PNG_COMPRESSION, 3]):
        raise TextureError(f"cannot write {path}")


def coverage_image(coverage: np.ndarray, size: int) -> np.ndarray:
    """The coverage flags at ``size`` px (nearest: the flags stay flags)."""
    if coverage.shape[0] == size:
        return coverage
    return cv2.resize(coverage, (size, size), interpolation=cv2.INTER_NEAREST)
