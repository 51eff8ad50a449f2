"""The views stage's outputs as the classify stage reads them: its silhouettes and their scale."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.classify import preprocess, section
from pipeline.classify.errors import ViewsInputError


def read_silhouettes(views_dir: Path, names: tuple[str, ...] = preprocess.CASCADE_VIEWS) -> dict[str, np.ndarray]:
    """The views stage's silhouettes as bool arrays; `ViewsInputError` naming a missing or empty one."""
    views_dir = Path(views_dir)
    doc_path = views_dir / "views.json"
    entries: dict[str, Any] = {}
    if doc_path.is_file():
        try:
            entries = json.loads(doc_path.read_text()).get("views", {})
        except ValueError as exc:
            raise ViewsInputError(f"{doc_path} is not readable JSON: {exc}") from exc
    out = {}
    for n in names:
        f = views_dir / entries.get(n, {}).get("silhouette", f"silhouette_{n}.png")
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) if f.is_file() else None
        if img is None:
            raise ViewsInputError(f"silhouette {f} is missing or unreadable (expected a 0/255 PNG from the views stage)")
        sil = img > 127
        if not sil.any():
            raise ViewsInputError(f"silhouette {f} is empty: the {n} view shows no product")
        out[n] = sil
    return out


def views_scale(views_dir: Path, name: str) -> float:
    """mm per pixel of view `name` in the views stage's views.json (its default where none is recorded)."""
    doc_path = Path(views_dir) / "views.json"
    if not doc_path.is_file():
        return section.MM_PER_PX
    try:
        v = json.loads(doc_path.read_text()).get("views", {}).get(name, {}).get("mm_per_px", section.MM_PER_PX)
        scale = float(v)
    except (ValueError, TypeError, AttributeError) as exc:
        raise ViewsInputError(f"{doc_path}: the {name} view's mm_per_px is not a number: {exc}") from exc
    if not scale > 0:
        raise ViewsInputError(f"{doc_path}: the {name} view's mm_per_px is {scale}, expected a positive scale")
    return scale
