"""One whole simulated capture, written as a capture folder (see ``docs/sim.md``):
``images/``, ``background/``, ``rig.json``, ``colmap/``, ``capture.json`` and ``truth/``.

:func:`simulate_capture` does everything. The pieces are public so that a capture taken
through the emulated devices (lights, turntable, trigger, cameras) writes the same folder:
:func:`capture_views` (the views a capture takes), :func:`write_image` (one view's PNG),
:func:`write_calibration` (``rig.json`` and COLMAP), :func:`write_truth` (``truth/``),
:func:`capture_record` and :func:`write_capture_json`.
"""
from __future__ import annotations

import datetime as _dt
import json
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from sim.degrade import Degradations, apply_sensor, exposure_gain, validate_cameras
from sim.errors import ProductError, SimError
from sim.products import Appearance, Product, from_archetype, from_mesh_file, random_product
from sim.render import SimScene, background_noise_seed, build_scene, check_light_levels, view_noise_seed
from sim.rig import Rig, View, rig_preset, write_colmap, write_rig_json

#: Nominal exposure time of the rig's cameras, microseconds (scaled by exposure variation).
EXPOSURE_US = 8000.0
#: Products reaching further than this from the plate centre cover the printed targets, mm.
TARGET_CLEAR_RADIUS_MM = 165.0


def resolve_product(product: Product | str | Path | None, seed: int,
                    params: dict[str, float] | None = None) -> Product:
    """A :class:`Product` from what a caller names: a Product; a six-digit archetype code
    (with ``params`` overriding its defaults); a mesh file path; or ``None`` for a random
    catalog product drawn from ``seed``."""
    if isinstance(product, Product):
        return product
    if product is None:
        return random_product(np.random.default_rng([int(seed) & 0xFFFFFFFF, 10]))
    text = str(product)
    if isinstance(product, str) and len(text) == 6 and text.isdigit():
        return from_archetype(text, params)
    if params:
        raise ProductError(f"parameters {sorted(params)} apply to catalog archetypes only, not to '{text}'")
    return from_mesh_file(Path(text))


def capture_views(scene: SimScene) -> list[View]:
    """The views a capture of ``scene`` takes: every camera at every turntable position,
    less the missing cameras."""
    return scene.rig.views(skip_cameras=scene.degradations.missing_cameras)


def write_calibration(out_dir: Path, rig: Rig, views: Sequence[View]) -> None:
    """``rig.json`` and ``colmap/`` of ``views``."""
    write_rig_json(Path(out_dir) / "rig.json", rig, views)
    write_colmap(Path(out_dir) / "colmap", rig, views)


def truth_record(scene: SimScene) -> dict[str, Any]:
    """The ``truth/truth.json`` document of ``scene``."""
    p = scene.product
    return {
        "version": 1,
        "units": "mm",
        "product": p.name,
        "archetype": p.archetype,
        "parameters": p.parameters,
        "pose": scene.pose.tolist(),
        "source": p.source,
        "mesh": "truth/mesh.ply",
        "appearance": scene.appearance.to_json(),
        "seed": scene.seed,
        "degradations": scene.degradations.to_json(),
        "real_camera_poses": scene.camera_offsets,
    }


def write_truth(out_dir: Path, scene: SimScene, views: Sequence[View], depth: bool = True,
                masks: bool = True) -> None:
    """``truth/``: the product mesh in rig frame, ``truth.json``, and per view the mask and
    (when ``depth``) the depth map. Renders the masks itself; :func:`simulate_capture` writes
    them as it goes instead."""
    out = Path(out_dir)
    write_truth_meta(out, scene)
    if masks:
        for v in views:
            _write_truth_view(out, v.name, *scene.render_truth(v.camera, v.turntable_deg), depth)


def write_truth_meta(out_dir: Path, scene: SimScene) -> None:
    t = Path(out_dir) / "truth"
    t.mkdir(parents=True, exist_ok=True)
    scene.truth_mesh.export(str(t / "mesh.ply"))
    (t / "truth.json").write_text(json.dumps(truth_record(scene), indent=1))


def fine_truth_masks(product: Product | str | Path | None = None, rig: Rig | str = "default", seed: int = 0, scale: int = 2,
                     *, params: dict[str, float] | None = None, yaw_deg: float | None = None,
                     offset_mm: tuple[float, float] | None = None, degradations: Degradations | None = None,
                     ) -> dict[str, np.ndarray]:
    """The truth masks of the capture that :func:`simulate_capture` makes with the same
    arguments, rendered at ``scale`` times each camera's resolution: {view name: (scale h,
    scale w) bool}. A pixel (i, j) of view ``v`` at full resolution covers the fine pixels
    ``scale i .. scale i + scale - 1`` (and so for j); the fine camera's intrinsics are
    ``K[:2] * scale`` with the principal point at ``(c + 0.5) * scale - 0.5``. For
    benchmarks: an ideal visual hull carved from these is closer to the product's own than
    one carved from the full-resolution truth masks, whose boundaries are a pixel staircase."""
    from dataclasses import replace

    if int(scale) != scale or scale < 1:
        raise SimError(f"scale must be a whole number of at least 1, got {scale!r}")
    rig = rig_preset(rig) if isinstance(rig, str) else rig

    def fine(c):
        K = np.array(c.K, float)
        K[:2] *= scale
        K[0, 2] = (c.K[0, 2] + 0.5) * scale - 0.5
        K[1, 2] = (c.K[1, 2] + 0.5) * scale - 0.5
        return replace(c, width=c.width * scale, height=c.height * scale, K=K)

    fine_rig = replace(rig, cameras=tuple(fine(c) for c in rig.cameras))
    validate_cameras(degradations or Degradations(), [c.id for c in rig.cameras])
    scene = build_scene(resolve_product(product, seed, params), fine_rig, seed, degradations, yaw_deg, offset_mm)
    return {v.name: scene.render_truth(v.camera, v.turntable_deg)[0] > 0 for v in capture_views(scene)}


def _write_truth_view(out: Path, name: str, mask: np.ndarray, depth_mm: np.ndarray, depth: bool) -> None:
    import cv2

    (out / "truth" / "masks").mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out / "truth" / "masks" / f"{name}.png"), mask):
        raise SimError(f"cannot write mask {out / 'truth' / 'masks' / f'{name}.png'}")
    if depth:
        (out / "truth" / "depth").mkdir(parents=True, exist_ok=True)
        np.save(out / "truth" / "depth" / f"{name}.npy", depth_mm.astype(np.float32))


def write_image(path: str | Path, rgb: np.ndarray) -> Path:
    """Write one view's (h, w, 3) uint8 RGB image as the capture folder's 8-bit PNG (OpenCV's
    default PNG settings, so equal images give equal files)."""
    import cv2

    path = Path(path)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise SimError(f"cannot write image {path}")
    return path


def _iso(t: float) -> str:
    return _dt.datetime.fromtimestamp(t, _dt.timezone.utc).isoformat(timespec="milliseconds")


def capture_record(scene: SimScene, views: Sequence[View], light_levels: Sequence[float], started: float,
                   finished: float, warnings: Sequence[str], product_id: str | None = None) -> dict[str, Any]:
    """The ``capture.json`` document. ``started``/``finished`` are POSIX times."""
    rig = scene.rig
    recs = []
    for v in views:
        gain = exposure_gain(scene.degradations, view_noise_seed(scene.seed, v.camera_index, v.turntable_index))
        recs.append({"name": v.name, "image": v.image, "camera": v.camera, "turntable_index": v.turntable_index,
                     "turntable_deg": v.turntable_deg, "exposure_us": round(EXPOSURE_US * gain, 3),
                     "exposure_relative": round(gain, 6)})
    return {
        "version": 1,
        "simulated": True,
        "product": {"id": product_id or scene.product.name, "sku": None, "source": scene.product.source},
        "seed": scene.seed,
        "rig": rig.name,
        "started_at": _iso(started),
        "finished_at": _iso(finished),
        "light_levels": [{"channel": li.channel, "name": li.name, "level": float(light_levels[li.channel])}
                         for li in rig.lights],
        "turntable_deg": list(rig.turntable_deg),
        "degradations": scene.degradations.to_json(),
        "views": recs,
        "warnings": list(warnings),
    }


def write_capture_json(out_dir: Path, record: dict[str, Any]) -> None:
    (Path(out_dir) / "capture.json").write_text(json.dumps(record, indent=1))


def capture_warnings(scene: SimScene, light_levels: Sequence[float]) -> list[str]:
    """What an operator should know about this capture."""
    out = []
    r = float(np.max(np.linalg.norm(scene.truth_mesh.vertices[:, :2], axis=1)))
    if r > TARGET_CLEAR_RADIUS_MM:
        out.append(f"product reaches {r:.0f} mm from the plate centre and covers plate targets "
                   f"(clear radius {TARGET_CLEAR_RADIUS_MM:.0f} mm)")
    out_of_frame = [v.name for v in capture_views(scene) if not _in_frame(scene, v)]
    if out_of_frame:
        out.append(f"product extends beyond the image in {len(out_of_frame)} views "
                   f"({', '.join(out_of_frame[:4])}{', ...' if len(out_of_frame) > 4 else ''})")
    for cam in scene.degradations.missing_cameras:
        out.append(f"camera {cam} delivered no images")
    if max(light_levels) == 0.0:
        out.append("all lights are off")
    if scene.degradations.off_calibration:
        cams = list(scene.degradations.off_calibration_cameras) or ["all cameras"]
        out.append(f"simulated off calibration: {', '.join(cams)}")
    return out


def _in_frame(scene: SimScene, view: View) -> bool:
    """Whether the whole product projects inside the image of ``view``."""
    try:
        pts = scene.truth_mesh.convex_hull.vertices
    except Exception:  # degenerate (flat) meshes have no hull
        pts = scene.truth_mesh.vertices
    cam = scene.rig.camera(view.camera)
    R, t = scene.view_pose(view.camera, view.turntable_deg)
    xc = pts @ R.T + t
    if np.any(xc[:, 2] <= 0):
        return False
    px = xc[:, :2] / xc[:, 2:] @ cam.K[:2, :2].T + cam.K[:2, 2]
    return bool(np.all(px >= -0.5) and np.all(px[:, 0] <= cam.width - 0.5) and np.all(px[:, 1] <= cam.height - 0.5))


#: Sub-folder of a capture with the empty rig's view images (same names as ``images/``).
BACKGROUND_DIR = "background"


def write_background(out_dir: Path, scene: SimScene, views: Sequence[View],
                     light_levels: Sequence[float] | None = None) -> None:
    """``background/``: every view of the empty rig, as the rig's calibration capture recorded
    it (for captures taken through the emulated devices; :func:`simulate_capture` writes the
    same images itself)."""
    folder = Path(out_dir) / BACKGROUND_DIR
    folder.mkdir(parents=True, exist_ok=True)
    for v in views:
        clean = scene.render_background(v.camera, v.turntable_deg, light_levels)
        img = apply_sensor(clean, scene.degradations, background_noise_seed(v.camera_index, v.turntable_index))
        write_image(folder / f"{v.name}.png", img)


def _prepare_out(out_dir: Path) -> Path:
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise SimError(f"capture folder {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    for sub in ("images", "truth", "colmap", BACKGROUND_DIR):  # a previous capture's views would linger
        if (out / sub).is_dir():
            shutil.rmtree(out / sub)
    (out / "images").mkdir()
    return out


def simulate_capture(
    out_dir: str | Path,
    product: Product | str | Path | None = None,
    rig: Rig | str = "default",
    seed: int = 0,
    *,
    params: dict[str, float] | None = None,
    yaw_deg: float | None = None,
    offset_mm: tuple[float, float] | None = None,
    appearance: Appearance | str | None = None,
    degradations: Degradations | None = None,
    light_levels: Sequence[float] | None = None,
    truth: bool = True,
    depth: bool = True,
    product_id: str | None = None,
    background: bool = True,
    on_frame: Callable[[Path, np.ndarray], None] | None = None,
) -> Path:
    """Capture ``product`` on ``rig`` and write the capture folder ``out_dir``; returns it.

    product : a :class:`~sim.products.Product`, a six-digit archetype code (``params``
        override its defaults), a mesh file path, or ``None`` for a random catalog product.
    rig : a :class:`~sim.rig.Rig` or a preset name (``default``, ``ci``).
    seed : fixes placement, appearance, random product and sensor noise: the same arguments
        give byte-identical images, calibration and truth (``capture.json`` differs only in
        its timestamps).
    yaw_deg, offset_mm : placement on the plate (random from ``seed`` when ``None``).
    appearance : an :class:`~sim.products.Appearance` or one of ``label``, ``glossy``,
        ``matte``, ``low_texture`` (random when ``None``).
    light_levels : one 0..1 level per rig light channel (all on when ``None``).
    truth, depth : write ``truth/`` (and its depth maps).
    background : write ``background/``: every view of the empty rig, as the rig's calibration
        capture (the plate without a product, same cameras, turntable positions and lights)
        recorded it; the segmentation differences each image against its view's background.
    on_frame : called with (path, RGB image) of every view's image once it is written, as a
        camera's frame is handed on (`drivers.Rig.capture`); from the writing threads.
    """
    started = time.time()
    rig = rig_preset(rig) if isinstance(rig, str) else rig
    levels = check_light_levels(rig, light_levels)  # check cheap inputs before building
    validate_cameras(degradations or Degradations(), [c.id for c in rig.cameras])
    prod = resolve_product(product, seed, params)
    scene = build_scene(prod, rig, seed, degradations, yaw_deg, offset_mm, appearance)
    views = capture_views(scene)
    out = _prepare_out(Path(out_dir))
    if background:
        (out / BACKGROUND_DIR).mkdir()

    def finish_image(view: View, clean: np.ndarray) -> None:
        # the same as scene.render_view(...) with this view's noise seed, split so that the
        # sensor model runs beside the renderer
        img = apply_sensor(clean, scene.degradations, view_noise_seed(seed, view.camera_index, view.turntable_index))
        write_image(out / view.image, img)
        if on_frame is not None:
            on_frame(out / view.image, img)

    def finish_background(view: View, clean: np.ndarray) -> None:
        img = apply_sensor(clean, scene.degradations, background_noise_seed(view.camera_index, view.turntable_index))
        write_image(out / BACKGROUND_DIR / f"{view.name}.png", img)

    # the renderer is single-threaded: the sensor model and file writing run beside it
    with ThreadPoolExecutor(max_workers=2) as pool:
        pending = []
        for v in views:
            pending.append(pool.submit(finish_image, v, scene.render_clean(v.camera, v.turntable_deg, levels)))
            if background:
                pending.append(pool.submit(finish_background, v, scene.render_background(v.camera, v.turntable_deg, levels)))
            if truth:
                mask, dmap = scene.render_truth(v.camera, v.turntable_deg)
                pending.append(pool.submit(_write_truth_view, out, v.name, mask, dmap, depth))
            if len(pending) > 8:  # bound the memory held by queued images
                pending.pop(0).result()
        for f in pending:
            f.result()
    write_calibration(out, rig, views)
    if truth:
        write_truth_meta(out, scene)
    record = capture_record(scene, views, levels, started, time.time(), capture_warnings(scene, levels), product_id)
    write_capture_json(out, record)
    return out
