"""The texture stage on simulated captures of catalog products, against the truth product and
against the peer baseline (the visual hull textured by the same baker).

For each appearance kind (label, glossy, matte, low_texture) and each product, a capture is
simulated (`sim.capture.simulate_capture`), processed through the chain (`station.process`:
reconstruct .. model, then the texture stage, .. validate), and the textured model
(``texture/model_textured.glb``, read back from the file) and the truth product are rendered from
novel cameras between the rig's rings and azimuths under the capture's lights (the simulated
rig's renderer, pyrender). Inside the truth product's mask: PSNR (8-bit sRGB) and SSIM (each
channel, averaged over the mask). The baseline: the visual hull of the same capture
(``reconstruct/mesh.ply``), laid out in box-projection charts and baked by the same baker,
rendered and compared the same way, with its triangle count and GLB size.

    .venv/bin/python benchmarks/texture.py --per-kind 2 --out /tmp/texture-bench
    .venv/bin/python benchmarks/texture.py --per-kind 2 --out /tmp/texture-bench --docs   # the table into docs/texture.md

The bake's seconds are the texture stage's ``bake`` timing (in the chain's process: the images
are already decoded), with the machine's load average beside them.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from sim.gl_context import OrderedScene, render_lock, render_scene, shared_context  # noqa: E402  (EGL, before pyrender)

import pyrender  # noqa: E402
from skimage.metrics import structural_similarity  # noqa: E402

from catalog.model import GLTF_FROM_PRODUCT  # noqa: E402
from pipeline.stage import read_stage  # noqa: E402
from pipeline.reconstruct.capture import load_capture  # noqa: E402
from pipeline.texture import TextureConfig, bake_texture, chart_atlas, texture_model  # noqa: E402
from pipeline.texture.inputs import capture_views, rig_lighting  # noqa: E402
from pipeline.texture.exports import write_textured_glb  # noqa: E402
from pipeline.texture.output import texture_image  # noqa: E402
from pipeline.texture.stage import material_roughness  # noqa: E402
from sim.capture import resolve_product, simulate_capture  # noqa: E402
from sim.products import APPEARANCE_KINDS  # noqa: E402
from sim.render import _GL_TO_CV, ZFAR_MM, ZNEAR_MM, _product_mesh, build_scene  # noqa: E402
from sim.rig import look_at, rig_preset  # noqa: E402
from station.process import process_capture  # noqa: E402

DOC = ROOT / "docs" / "texture.md"
BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"
#: The products of each kind, in turn: (archetype code, parameters).
PRODUCTS = (("050101", {}), ("020101", {"width": 110.0, "depth": 70.0, "height": 160.0}),
            ("040101", {}), ("030101", {}))
#: Novel cameras: elevations between the rig's rings, deg; azimuths between its cameras'.
NOVEL_ELEVATIONS = (17.5, 45.0)
NOVEL_AZIMUTHS = (33.75, 123.75, 213.75, 303.75)
NOVEL_DISTANCE_MM = 700.0


def _cameras(rig, aim_z: float):
    """(K, R, t) of the novel cameras (the rig's first camera's intrinsics)."""
    K = rig.cameras[0].K
    out = []
    for e in NOVEL_ELEVATIONS:
        for a in NOVEL_AZIMUTHS:
            er, ar = np.radians(e), np.radians(a)
            c = np.array([np.cos(er) * np.cos(ar), np.cos(er) * np.sin(ar), np.sin(er)]) * NOVEL_DISTANCE_MM
            R, t = look_at(c + [0.0, 0.0, aim_z], (0.0, 0.0, aim_z))
            out.append((K, R, t))
    return out


def _render(mesh: pyrender.Mesh, rig, levels, K, R, t, size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(uint8 sRGB image, mask) of ``mesh`` (rig frame) under the rig's lights at turntable 0;
    ``size`` (width, height) px, else the rig's first camera's."""
    from pyrender.constants import RenderFlags

    w, h = size or (rig.cameras[0].width, rig.cameras[0].height)
    scene = OrderedScene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0, 0.0, 0.0])
    scene.add(mesh)
    for light in rig.lights:
        if light.type == "directional":
            scene.add(pyrender.DirectionalLight(color=np.array(light.color), intensity=levels[light.channel] *
                                                light.max_intensity), pose=light.pose)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    scene.add(pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, znear=ZNEAR_MM, zfar=ZFAR_MM),
              pose=np.linalg.inv(T) @ _GL_TO_CV)
    ctx = shared_context()
    with render_lock:
        ctx.offscreen.viewport_width, ctx.offscreen.viewport_height = w, h
        rgba = render_scene(ctx, scene, RenderFlags.RGBA | RenderFlags.SKIP_CULL_FACES, 4)[0]
        depth = render_scene(ctx, scene, RenderFlags.DEPTH_ONLY | RenderFlags.SKIP_CULL_FACES, 0)
    return np.ascontiguousarray(rgba[..., :3]), np.asarray(depth) > 0


def _scores(truth: np.ndarray, mask: np.ndarray, got: np.ndarray) -> tuple[float, float]:
    """(PSNR dB, SSIM) of ``got`` against ``truth`` inside ``mask``."""
    a, b = truth.astype(np.float64), got.astype(np.float64)
    mse = float(np.mean((a[mask] - b[mask]) ** 2))
    psnr = 10 * np.log10(255.0 ** 2 / max(mse, 1e-9))
    ys, xs = np.nonzero(mask)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    ssim = [structural_similarity(a[y0:y1, x0:x1, c], b[y0:y1, x0:x1, c], data_range=255.0, full=True)[1]
            for c in range(3)]
    return psnr, float(np.mean(np.mean(ssim, axis=0)[mask[y0:y1, x0:x1]]))


def _glb_mesh(path: Path, pose: np.ndarray) -> trimesh.Trimesh:
    """The mesh of a textured GLB written by the texture stage, back in the rig frame (mm)."""
    mesh = trimesh.load(path, force="mesh")
    mesh.apply_transform(pose @ np.linalg.inv(GLTF_FROM_PRODUCT))
    return mesh


def _hull_baseline(job: Path, pose: np.ndarray, cfg: TextureConfig, out: Path) -> dict:
    """The visual hull in the product frame, charted, baked and written as a GLB as the model is
    (the same writer: JPEG texture, the same material)."""
    rec = read_stage(job, "reconstruct")
    hull = trimesh.load(job / "reconstruct" / "mesh.ply", process=False)
    hull.apply_transform(np.linalg.inv(pose))
    cap, views = capture_views(job, job / "capture", rec)
    lighting, _ = rig_lighting(cap)
    t0 = time.perf_counter()
    laid = chart_atlas(hull, cfg.bake_size)
    res = bake_texture(laid, pose, views, cfg, lighting)
    seconds = time.perf_counter() - t0
    size = write_textured_glb(laid, texture_image(res.colour, cfg.size), out, roughness=material_roughness(cfg, res),
                              size=cfg.size)
    return {"triangles": int(len(hull.faces)), "bytes": size, "bake_s": round(seconds, 2), "coverage": res.seen_share,
            "roughness": res.roughness}


def _compare(scene, meshes: dict[str, trimesh.Trimesh], levels) -> dict[str, list[tuple[float, float]]]:
    """PSNR and SSIM of each textured mesh (rig frame) against the truth from every novel camera."""
    truth = _product_mesh(scene.product, scene.appearance, scene.pose)[0]
    pr = {k: pyrender.Mesh.from_trimesh(m) for k, m in meshes.items()}
    out: dict[str, list[tuple[float, float]]] = {k: [] for k in meshes}
    aim = float(scene.truth_mesh.bounds[1][2]) / 2.0
    for K, R, t in _cameras(scene.rig, aim):
        ref, mask = _render(truth, scene.rig, levels, K, R, t)
        for k, m in pr.items():
            out[k].append(_scores(ref, mask, _render(m, scene.rig, levels, K, R, t)[0]))
    return out


#: The figure's views: this many pixels square, from in front of the product (the front view's
#: side, -Y) at this elevation, framing this much of the product's height.
FIGURE_PX = 1024
FIGURE_ELEVATION_DEG = 10.0
FIGURE_FRAME = 1.25


def _figure(scene, meshes: dict[str, trimesh.Trimesh], levels, path: Path) -> None:
    """The truth, the textured model and the textured hull side by side, each rendered at
    `FIGURE_PX` px square from in front of the product, written to ``path`` (PNG)."""
    top = float(scene.truth_mesh.bounds[1][2])
    er = np.radians(FIGURE_ELEVATION_DEG)
    eye = np.array([0.0, -np.cos(er), np.sin(er)]) * NOVEL_DISTANCE_MM + [0.0, 0.0, top / 2]
    R, t = look_at(eye, (0.0, 0.0, top / 2))
    f = FIGURE_PX * NOVEL_DISTANCE_MM / (FIGURE_FRAME * top)
    K = np.array([[f, 0.0, (FIGURE_PX - 1) / 2], [0.0, f, (FIGURE_PX - 1) / 2], [0.0, 0.0, 1.0]])
    truth = _product_mesh(scene.product, scene.appearance, scene.pose)[0]
    images = [_render(truth, scene.rig, levels, K, R, t, (FIGURE_PX, FIGURE_PX))[0]]
    images += [_render(pyrender.Mesh.from_trimesh(m), scene.rig, levels, K, R, t, (FIGURE_PX, FIGURE_PX))[0]
               for m in meshes.values()]
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.hstack(images), cv2.COLOR_RGB2BGR))


def _rebake(job: Path) -> float:
    """Run the texture stage again on the finished job (the baker as it is now), its images
    decoded first as the chain's earlier stages leave them (`FRAMES`); the CPU seconds it took."""
    for v in load_capture(job / "capture").views:
        v.read_image()
    c0 = time.process_time()
    texture_model(job, capture_dir=job / "capture")
    return time.process_time() - c0


def run_product(kind: str, index: int, args) -> dict:
    """One product of ``kind``: capture, chain, the hull baseline and the comparisons."""
    code, params = PRODUCTS[index % len(PRODUCTS)]
    seed = 100 + 17 * index + APPEARANCE_KINDS.index(kind)
    work = Path(args.out) / f"{kind}-{index}"
    cap, job = work / "capture", work / "job"
    rig = rig_preset(args.rig)
    product = resolve_product(code, seed, params)
    if not (cap / "capture.json").is_file():
        simulate_capture(cap, product, rig, seed, appearance=kind)
    if not (job / "report.json").is_file():
        process_capture(cap, job, archetype=code)
    cpu_s = _rebake(job)
    tex = json.loads((job / "texture" / "stage.json").read_text())
    model = json.loads((job / "model" / "model.json").read_text())
    pose = np.asarray(model["pose_in_rig"], float)
    cfg = TextureConfig.from_options(tex["config"])
    hull = _hull_baseline(job, pose, cfg, work / "hull_textured.glb")
    scene = build_scene(product, rig, seed, appearance=kind)
    levels = [x["level"] for x in json.loads((cap / "capture.json").read_text())["light_levels"]]
    meshes = {"model": _glb_mesh(job / "texture" / "model_textured.glb", pose),
              "hull": _glb_mesh(work / "hull_textured.glb", pose)}
    scores = _compare(scene, meshes, levels)
    if getattr(args, "figure", None) and kind == "label" and index == 0:
        _figure(scene, meshes, levels, Path(args.figure))
    row = {"kind": kind, "product": code, "seed": seed, "bake_s": tex["timings_s"]["bake"],
           "bake_cpu_s": tex["results"]["bake_cpu_s"], "stage_cpu_s": round(cpu_s, 2),
           "coverage": tex["results"]["coverage"], "layout": tex["results"]["layout"],
           "roughness": tex["results"].get("roughness"),
           "truth_roughness": json.loads((cap / "truth" / "truth.json").read_text())["appearance"]["roughness"],
           "model_triangles": model["mesh"]["triangles"],
           "model_glb_bytes": (job / "texture" / "model_textured.glb").stat().st_size, "hull": hull,
           "load_avg": round(os.getloadavg()[0], 1)}
    for k, vals in scores.items():
        row[f"{k}_psnr"] = [round(p, 2) for p, _ in vals]
        row[f"{k}_ssim"] = [round(s, 4) for _, s in vals]
    return row


def _table(rows: list[dict]) -> str:
    """The markdown table: per kind, median and worst of the per-product median PSNR / SSIM."""
    lines = ["| kind | products | model PSNR median / worst (dB) | hull PSNR median / worst (dB) | model SSIM median / "
             "worst | hull SSIM median / worst | coverage | bake s: CPU median, max (wall median) | model triangles / GLB MB | "
             "hull triangles / GLB MB |", "| --- " * 10 + "|"]
    for kind in APPEARANCE_KINDS:
        rs = [r for r in rows if r["kind"] == kind]
        if not rs:
            continue

        def med_worst(key, worst=min):
            vals = [float(np.median(r[key])) for r in rs]
            return f"{np.median(vals):.2f} / {worst(min(r[key]) for r in rs):.2f}"
        bake = [r["bake_cpu_s"] for r in rs]
        lines.append(
            f"| {kind} | {len(rs)} | {med_worst('model_psnr')} | {med_worst('hull_psnr')} | {med_worst('model_ssim')} | "
            f"{med_worst('hull_ssim')} | {np.median([r['coverage'] for r in rs]):.3f} | "
            f"{np.median(bake):.2f}, {max(bake):.2f} ({np.median([r['bake_s'] for r in rs]):.2f}) | "
            f"{int(np.median([r['model_triangles'] for r in rs]))} / {np.median([r['model_glb_bytes'] for r in rs]) / 1e6:.1f} | "
            f"{int(np.median([r['hull']['triangles'] for r in rs]))} / "
            f"{np.median([r['hull']['bytes'] for r in rs]) / 1e6:.1f} |")
    return "\n".join(lines)


def _write_docs(table: str, command: str) -> None:
    text = DOC.read_text()
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{DOC} has no {BEGIN} / {END} markers")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    DOC.write_text(f"{head}{BEGIN}\n`{command}`\n\n{table}\n{END}{tail}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--per-kind", type=int, default=2, help="products per appearance kind")
    ap.add_argument("--kinds", default=",".join(APPEARANCE_KINDS), help="appearance kinds, comma-separated")
    ap.add_argument("--rig", default="default", help="rig preset (default, ci)")
    ap.add_argument("--out", required=True, help="work folder (captures, jobs, results.json)")
    ap.add_argument("--docs", action="store_true", help="write the table into docs/texture.md")
    ap.add_argument("--figure", default="", help="write the first labelled product's truth, model and hull, "
                    f"{FIGURE_PX} px each from the front, side by side to this PNG")
    args = ap.parse_args(argv)
    rows = []
    for kind in args.kinds.split(","):
        for i in range(args.per_kind):
            row = run_product(kind, i, args)
            rows.append(row)
            print(f"{kind} {row['product']}: model PSNR {np.median(row['model_psnr']):.2f} dB SSIM "
                  f"{np.median(row['model_ssim']):.3f}, hull {np.median(row['hull_psnr']):.2f} dB "
                  f"{np.median(row['hull_ssim']):.3f}, bake {row['bake_cpu_s']:.2f} s CPU, {row['bake_s']:.2f} s wall "
                  f"(load {row['load_avg']})", flush=True)
    Path(args.out, "results.json").write_text(json.dumps(rows, indent=1))
    table = _table(rows)
    print(table)
    if args.docs:
        _write_docs(table, "python benchmarks/texture.py " + " ".join(argv if argv is not None else sys.argv[1:]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
