"""Contact sheets: the images of a capture folder as one labelled grid."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from rigformat import RigFileError, read_rig
from sim.errors import SimError


def contact_sheet(capture_dir: str | Path, out_path: str | Path, turntable_index: int | None = 0,
                  thumb_width: int = 192, columns: int | None = None, quality: int = 80) -> Path:
    """Write a grid of every view of ``capture_dir`` at ``turntable_index`` (``None``: all
    views) to ``out_path`` (JPEG or PNG by suffix), each thumbnail labelled with its view
    name and ring. Returns ``out_path``."""
    import cv2

    cap = Path(capture_dir)
    try:
        rig = read_rig(cap / "rig.json")
    except RigFileError as exc:
        raise SimError(f"{cap} is not a capture folder ({exc})") from exc
    rings = {c.id: c.ring for c in rig.cameras}
    views = [v for v in rig.views if turntable_index is None or v.turntable_index == turntable_index]
    if not views:
        raise SimError(f"{cap}: no views at turntable index {turntable_index}")
    thumbs = []
    for v in views:
        img = cv2.imread(str(cap / v.image_path), cv2.IMREAD_COLOR)
        if img is None:
            raise SimError(f"{cap}: cannot read {v.image_path}")
        h = round(img.shape[0] * thumb_width / img.shape[1])
        t = cv2.resize(img, (thumb_width, h), interpolation=cv2.INTER_AREA)
        cv2.putText(t, f"{v.name} {rings.get(v.camera, '')}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (20, 20, 20), 1, cv2.LINE_AA)
        thumbs.append(t)
    cols = columns or math.ceil(math.sqrt(len(thumbs)))
    rows = math.ceil(len(thumbs) / cols)
    th, tw = thumbs[0].shape[:2]
    sheet = np.full((rows * th, cols * tw, 3), 255, np.uint8)
    for i, t in enumerate(thumbs):
        r, c = divmod(i, cols)
        sheet[r * th:r * th + t.shape[0], c * tw:c * tw + tw] = t
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if out.suffix.lower() in (".jpg", ".jpeg") else []
    if not cv2.imwrite(str(out), sheet, params):
        raise SimError(f"cannot write contact sheet {out}")
    return out
