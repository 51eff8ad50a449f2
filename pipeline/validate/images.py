"""The validation stage's pictures: the reference's vertices coloured by their distance
(``deviation.png``, the paper's Figure 13) and the measured half-profiles and the model's
silhouette over the views (``overlay.png``, Figure 8)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh

from pipeline.measure.silhouette import load_views, vertical_profile


def deviation_image(reference: trimesh.Trimesh, d: np.ndarray, path: Path, vmax: float = 2.0, title: str = "") -> None:
    """Front (X-Z) and side (Y-Z) scatter of the reference vertices coloured by distance."""
    import matplotlib  # the plotting library, loaded only when a picture is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    V = np.asarray(reference.vertices)
    fig, axes = plt.subplots(1, 2, figsize=(9, 6), constrained_layout=True)
    for ax, (i, name) in zip(axes, ((0, "front (X)"), (1, "side (Y)"))):
        order = np.argsort(V[:, 1 - i] * (1 if i == 0 else -1))  # far points first
        sc = ax.scatter(V[order, i], V[order, 2], c=d[order], s=2, cmap="jet", vmin=0, vmax=vmax)
        ax.set_aspect("equal")
        ax.set_xlabel(f"{name} mm")
        ax.set_ylabel("Z mm")
    fig.colorbar(sc, ax=axes, label="distance to the model, mm")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def overlay_image(job_dir: Path, model: trimesh.Trimesh, path: Path) -> bool:
    """The front and side silhouettes with the measured half-profiles and the model's own
    silhouette drawn over them (False when the views are missing)."""
    import matplotlib  # the plotting library, loaded only when a picture is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    try:
        views = load_views(Path(job_dir) / "views", names=("front", "right"), optional=())
    except Exception:
        return False
    mdoc = {}
    mp = Path(job_dir) / "measure" / "measurements.json"
    if mp.is_file():
        mdoc = json.loads(mp.read_text())
    fig, axes = plt.subplots(1, 2, figsize=(9, 7), constrained_layout=True)
    for ax, name in zip(axes, ("front", "right")):
        v = views[name]
        prof = vertical_profile(v)
        h, w = v.mask.shape
        u0 = float(v.origin_mm @ v.right)
        z0 = float(v.origin_mm @ -v.down)
        s = v.mm_per_px
        ax.imshow(v.mask, cmap="gray_r", alpha=0.35, extent=(u0 - s / 2, u0 + (w - 0.5) * s, z0 - (h - 0.5) * s, z0 + s / 2))
        ax.plot(prof.right, prof.z, "b-", lw=0.8, label="measured edge")
        ax.plot(prof.left, prof.z, "b-", lw=0.8)
        ax.plot(prof.centre, prof.z, "b:", lw=0.6)
        # model silhouette: section through the model's mesh
        i = 0 if name == "front" else 1
        sec = model.section(plane_origin=[0, 0, 0], plane_normal=[0, 1, 0] if i == 0 else [1, 0, 0])
        if sec is not None:
            for seg in sec.discrete:
                ax.plot(seg[:, i], seg[:, 2] + prof.z_bottom, "r-", lw=0.8)
        for rec in mdoc.get("measurements", []):
            if rec.get("z_mm") is not None and rec["view"] in ("front", "right") and rec["name"].startswith(("z_", "width", "depth", "lid", "cap", "neck", "shoulder", "dome", "cone", "seal", "crimp")):
                ax.axhline(rec["z_mm"] + prof.z_bottom, color="g", lw=0.4, alpha=0.6)
        ax.set_aspect("equal")
        ax.set_title(f"{name}: measured (blue), model (red), reference geometries (green)", fontsize=8)
        ax.set_xlabel("mm")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True
