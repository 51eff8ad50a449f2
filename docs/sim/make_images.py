"""Regenerate the images of docs/sim.md (run from the repository root):

    PYOPENGL_PLATFORM=egl .venv/bin/python docs/sim/make_images.py

contact_sheet.jpg: every camera of one default-rig capture at turntable position 0;
families.jpg: one catalog product per family (mid and high ring, cropped to the product);
scan_mask.jpg: a real scan and its truth mask.
"""
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from sim.capture import simulate_capture  # noqa: E402
from sim.contact import contact_sheet  # noqa: E402

HERE = Path(__file__).resolve().parent
tmp = Path(tempfile.mkdtemp())
cap = simulate_capture(tmp / "cap", "040102", rig="default", seed=7, appearance="label", depth=False)
contact_sheet(cap, HERE / "contact_sheet.jpg", 0, thumb_width=176, columns=5, quality=78)

tiles = []
for i, (code, look) in enumerate((("010102", "glossy"), ("020102", "matte"), ("030101", "label"),
                                  ("040202", "label"), ("050102", "glossy"))):
    c = simulate_capture(tmp / code, code, rig="ci", seed=20 + i, appearance=look, depth=False)
    crops = []
    for v in ("c09_t00", "c17_t00"):
        x = cv2.imread(str(c / "images" / f"{v}.png"))
        m = cv2.imread(str(c / "truth" / "masks" / f"{v}.png"), cv2.IMREAD_GRAYSCALE)
        ys, xs = np.nonzero(m)
        cy, cx = (ys.min() + ys.max()) / 2, (xs.min() + xs.max()) / 2
        h = max(ys.max() - ys.min(), (xs.max() - xs.min()) * 0.75) * 1.3 + 20
        w = h * 4 / 3
        y0, x0 = int(np.clip(cy - h / 2, 0, 480 - h)), int(np.clip(cx - w / 2, 0, 640 - w))
        crops.append(cv2.resize(x[y0:y0 + int(h), x0:x0 + int(w)], (240, 180), interpolation=cv2.INTER_AREA))
    t = np.vstack(crops)
    cv2.putText(t, f"{code} {look}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (20, 20, 20), 1, cv2.LINE_AA)
    tiles.append(t)
cv2.imwrite(str(HERE / "families.jpg"), np.hstack(tiles), [cv2.IMWRITE_JPEG_QUALITY, 80])

scan = HERE.parents[1] / "validation" / "real-scans" / "YcbMustardBottle.ply"
if scan.exists():
    c = simulate_capture(tmp / "scan", str(scan), rig="ci", seed=3, depth=False)
    pair = [cv2.imread(str(c / "images" / "c10_t00.png")), cv2.imread(str(c / "truth" / "masks" / "c10_t00.png"))]
    cv2.imwrite(str(HERE / "scan_mask.jpg"),
                np.hstack([cv2.resize(x, (320, 240), interpolation=cv2.INTER_AREA) for x in pair]),
                [cv2.IMWRITE_JPEG_QUALITY, 80])
print(f"wrote {HERE}/contact_sheet.jpg, families.jpg, scan_mask.jpg")
