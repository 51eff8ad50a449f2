"""The texture baker against a known label: a cylinder with a checkerboard wrapped around it,
seen by a ring of calibrated cameras rendered here by ray casting (the cylinder's own surface,
not the mesh), baked back onto a mesh of the cylinder with cylindrical texture coordinates and
compared with the truth; visibility, unseen texels, the lighting, and bad inputs."""
from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import trimesh

from pipeline.errors import PipelineError, StageInputError
from pipeline.texture import (BakeView, Lighting, TextureConfig, TextureError, bake_texture, chart_atlas,
                              texel_surface, texture_model)
from pipeline.texture.bake import SEEN, UNSEEN

RADIUS, HEIGHT = 40.0, 100.0
#: The side's texture coordinates: u across [0, 1], v in [SIDE_V0, 1]; the top in the corner below.
SIDE_V0 = 0.3
CHECKS_U, CHECKS_V = 12, 6
DARK, LIGHT = np.array([0.05, 0.10, 0.40]), np.array([0.85, 0.75, 0.20])   # linear RGB
TOP = np.array([0.30, 0.60, 0.30])
W, H, F = 320, 240, 380.0


def truth_side(az: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Linear albedo of the side at azimuth ``az`` (radians) and height ``z`` (mm)."""
    u = (az / (2 * math.pi)) % 1.0
    odd = (np.floor(u * CHECKS_U) + np.floor(z / HEIGHT * CHECKS_V)).astype(int) % 2
    return np.where(odd[..., None] == 1, LIGHT, DARK)


def cylinder_mesh(segments: int = 96, rows: int = 8) -> trimesh.Trimesh:
    """The cylinder split at its seam (azimuth 0), side u = azimuth / 2 pi, v = SIDE_V0 + (1 -
    SIDE_V0) z / HEIGHT; the top a disc in [0, 0.28]^2; the bottom (on the plate) likewise beside it."""
    az = np.linspace(0, 2 * math.pi, segments + 1)
    zs = np.linspace(0, HEIGHT, rows + 1)
    A, Z = np.meshgrid(az, zs)
    side_v = np.column_stack([RADIUS * np.cos(A.ravel()), RADIUS * np.sin(A.ravel()), Z.ravel()])
    side_uv = np.column_stack([A.ravel() / (2 * math.pi), SIDE_V0 + (1 - SIDE_V0) * Z.ravel() / HEIGHT])
    faces = []
    n = segments + 1
    for j in range(rows):
        for i in range(segments):
            a, b, c, d = j * n + i, j * n + i + 1, (j + 1) * n + i + 1, (j + 1) * n + i
            faces += [[a, b, c], [a, c, d]]
    verts, uvs = [side_v], [side_uv]
    base = len(side_v)
    for z, cu, up in ((HEIGHT, 0.14, True), (0.0, 0.44, False)):
        ring = np.column_stack([RADIUS * np.cos(az[:-1]), RADIUS * np.sin(az[:-1]), np.full(segments, z)])
        verts.append(np.vstack([[0, 0, z], ring]))
        uvs.append(np.vstack([[cu, 0.14], np.column_stack([cu + 0.13 * np.cos(az[:-1]), 0.14 + 0.13 * np.sin(az[:-1])])]))
        for i in range(segments):
            i1 = (i + 1) % segments
            faces.append([base, base + 1 + i, base + 1 + i1] if up else [base, base + 1 + i1, base + 1 + i])
        base += segments + 1
    mesh = trimesh.Trimesh(np.vstack(verts), np.array(faces), process=False)
    mesh.visual = trimesh.visual.TextureVisuals(uv=np.vstack(uvs))
    return mesh


def look_at(centre, target=(0.0, 0.0, 50.0)):
    c = np.asarray(centre, float)
    z = np.asarray(target, float) - c
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, -1.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ c


def cameras(n: int = 8, elevations=(15.0, 45.0), distance: float = 380.0):
    K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])
    out = []
    for e in elevations:
        for k in range(n):
            a = math.radians(360.0 * k / n + (22.5 if e > 30 else 0.0))
            er = math.radians(e)
            c = np.array([math.cos(er) * math.cos(a), math.cos(er) * math.sin(a), math.sin(er)])
            R, t = look_at(c * distance + np.array([0, 0, 50.0]))
            out.append((f"e{int(e)}a{k}", K, R, t))
    return out


def render(K, R, t, light: tuple[np.ndarray, float] | None = None, ss: int = 2, roughness: float | None = None):
    """(image uint8 gamma 2.2, mask bool) of the cylinder (rig frame = product frame) by ray
    casting ``ss`` x ``ss`` rays a pixel (a lens and sensor blur edges too)."""
    img, hit = _cast(K, R, t, light, ss, roughness)
    img = img.reshape(H, ss, W, ss, 3).mean(axis=(1, 3))
    mask = hit.reshape(H, ss, W, ss).mean(axis=(1, 3)) >= 0.5
    return np.clip(np.rint(255 * np.clip(img, 0, 1) ** (1 / 2.2)), 0, 255).astype(np.uint8), mask


def _cast(K, R, t, light, ss, roughness=None):
    """(linear colour (H ss, W ss, 3), hit) of rays through the sub-pixel centres."""
    off = (np.arange(ss) + 0.5) / ss - 0.5
    j = (np.arange(W)[:, None] + off[None, :]).ravel()[None, :]
    i = (np.arange(H)[:, None] + off[None, :]).ravel()[:, None]
    j, i = np.broadcast_arrays(j, i)
    d_cam = np.stack([(j - K[0, 2]) / K[0, 0], (i - K[1, 2]) / K[1, 1], np.ones_like(j, float)], axis=-1)
    d = d_cam @ R  # rows: R^T d
    o = -R.T @ t
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = 2 * (o[0] * d[..., 0] + o[1] * d[..., 1])
    c = o[0] ** 2 + o[1] ** 2 - RADIUS ** 2
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        s_side = (-b - np.sqrt(disc)) / (2 * a)
        s_top = (HEIGHT - o[2]) / d[..., 2]
    p_side = o + s_side[..., None] * d
    side = (disc > 0) & (s_side > 0) & (p_side[..., 2] >= 0) & (p_side[..., 2] <= HEIGHT)
    p_top = o + s_top[..., None] * d
    top = (s_top > 0) & (p_top[..., 0] ** 2 + p_top[..., 1] ** 2 <= RADIUS ** 2) & ~side
    img = np.zeros(side.shape + (3,))
    img[side] = truth_side(np.arctan2(p_side[side][:, 1], p_side[side][:, 0]), p_side[side][:, 2])
    img[top] = TOP
    if light is not None:
        ldir, rad = light
        n = np.zeros(side.shape + (3,))
        n[side] = np.column_stack([p_side[side][:, 0], p_side[side][:, 1], np.zeros(side.sum())]) / RADIUS
        n[top] = [0, 0, 1]
        view = -d / np.linalg.norm(d, axis=-1, keepdims=True)
        h = ldir + view
        h /= np.linalg.norm(h, axis=-1, keepdims=True)
        vh = np.clip(np.sum(view * h, axis=-1), 0, 1)
        fres = 0.04 + 0.96 * (1 - vh) ** 5
        nl = np.clip(n @ ldir, 0.001, 1.0)
        shade = rad * nl * (1 - fres) * 0.96 / math.pi
        img *= shade[..., None]
        if roughness is not None:  # glTF's specular lobe of a dielectric (Smith G, GGX D)
            nv = np.clip(np.abs(np.sum(n * view, axis=-1)), 0.001, 1.0)
            nh = np.clip(np.sum(n * h, axis=-1), 0.0, 1.0)
            k = (roughness + 1) ** 2 / 8
            g = nv / (nv * (1 - k) + k) * nl / (nl * (1 - k) + k)
            a2 = roughness ** 4
            d = a2 / (math.pi * (nh * nh * (a2 - 1) + 1) ** 2)
            img += (rad * nl * fres * g * d / (4 * nl * nv + 0.001) * (side | top))[..., None]
    return img, side | top


#: One light from the +X side (towards it, unit) and its radiance, for the shaded captures.
LIGHT_DIR = np.array([0.8, 0.2, 0.56]) / np.linalg.norm([0.8, 0.2, 0.56])
LIGHT_RADIANCE = 3.0


@functools.lru_cache(maxsize=None)
def _rendered(name: str, lit: bool, roughness: float | None = None):
    K, R, t = next((K, R, t) for n, K, R, t in cameras() if n == name)
    return render(K, R, t, (LIGHT_DIR, LIGHT_RADIANCE) if lit else None, roughness=roughness)


def bake_views(lit: bool = False, names=None, roughness: float | None = None):
    """The ring's views (or those named) as BakeViews, each rendered once per test session."""
    views = []
    for name, K, R, t in cameras():
        if names is None or name in names:
            img, mask = _rendered(name, lit, roughness)
            views.append(BakeView(name, K, np.zeros(5), R, t, 0.0, (lambda img=img, mask=mask: (img, mask))))
    return views


def side_truth_at_texels(size: int):
    """(rows, cols) of the side's texels and their truth colour (linear)."""
    r, c = np.mgrid[0:size, 0:size]
    u = (c + 0.5) / size
    v = 1 - (r + 0.5) / size
    sel = (v > SIDE_V0 + 0.01) & (v < 0.99) & (u > 0.01) & (u < 0.99)
    az = u[sel] * 2 * math.pi
    z = (v[sel] - SIDE_V0) / (1 - SIDE_V0) * HEIGHT
    return r[sel], c[sel], truth_side(az, z), z


def off_edges(cols, z, size, margin: float = 1.5):
    """The side's texels further than ``margin`` texels from the checker's edges."""
    u = (cols + 0.5) * CHECKS_U / size
    v = z / HEIGHT * CHECKS_V
    du = np.abs(u - np.round(u)) * size / CHECKS_U
    dv = np.abs(v - np.round(v)) * (1 - SIDE_V0) * size / CHECKS_V
    return (du > margin) & (dv > margin)


def psnr(a, b):
    return 10 * math.log10(1.0 / max(float(np.mean((a - b) ** 2)), 1e-12))


def to_srgb(x):
    x = np.clip(x, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


CFG = TextureConfig(bake_size=256, size=256, shading="none")


@pytest.fixture(scope="module")
def baked():
    return bake_texture(cylinder_mesh(), np.eye(4), bake_views(), CFG)


def test_checker_label_baked_back(baked):
    rows, cols, truth, z = side_truth_at_texels(CFG.bake_size)
    keep = (z > 3) & (z < HEIGHT - 3)   # the side, off its rims
    assert baked.coverage[rows[keep], cols[keep]].min() == SEEN
    keep &= off_edges(cols, z, CFG.bake_size)
    value = psnr(to_srgb(baked.colour[rows[keep], cols[keep]]), to_srgb(truth[keep]))
    assert value > 40.0, value
    # the checker's edges where the truth has them: along a row of the side, the light-dark
    # transitions of the baked texture lie within a texel of the truth's
    size = CFG.bake_size
    r = int(round((1 - (SIDE_V0 + (1 - SIDE_V0) * 0.42)) * size))
    lum_of = np.array([0.2126, 0.7152, 0.0722])
    lum = baked.colour[r, :] @ lum_of
    mid = 0.5 * (DARK @ lum_of + LIGHT @ lum_of)
    i = np.flatnonzero(np.diff((lum > mid).astype(int)) != 0)
    edges = i + 0.5 + (mid - lum[i]) / (lum[i + 1] - lum[i])   # in texels along u (centres at k + 0.5)
    expected = np.arange(1, CHECKS_U) * size / CHECKS_U
    assert len(edges) == CHECKS_U - 1, edges
    assert np.max(np.abs(edges - expected)) <= 0.75, edges - expected


def test_far_side_is_not_coloured_by_a_camera_that_cannot_see_it():
    # one camera on +X: the texels facing -X get no colour from it (unseen), those facing it do
    views = bake_views(names=("e15a0",))
    res = bake_texture(cylinder_mesh(), np.eye(4), views, CFG)
    rows, cols, truth, z = side_truth_at_texels(CFG.bake_size)
    u = (cols + 0.5) / CFG.bake_size
    az = u * 2 * math.pi
    back = (np.cos(az) < -0.2) & (z > 5) & (z < 95)
    front = (np.cos(az) > 0.6) & (z > 5) & (z < 95)
    assert np.all(res.coverage[rows[back], cols[back]] == UNSEEN)
    assert np.mean(res.coverage[rows[front], cols[front]] == SEEN) > 0.95
    assert res.views_used == ["e15a0"]
    assert 0.1 < res.seen_share < 0.5


def test_occlusion_by_the_model_itself():
    # a camera looking across the top at the far rim sees the near side's top edge, not the
    # texels of the far side below the rim that the cylinder hides
    mesh = cylinder_mesh()
    K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])
    R, t = look_at([300.0, 0.0, 130.0], (0.0, 0.0, 60.0))
    img, mask = render(K, R, t)
    view = BakeView("across", K, np.zeros(5), R, t, 0.0, lambda: (img, mask))
    res = bake_texture(mesh, np.eye(4), [view], CFG)
    rows, cols, _, z = side_truth_at_texels(CFG.bake_size)
    az = (cols + 0.5) / CFG.bake_size * 2 * math.pi
    hidden = (np.cos(az) < -0.3)
    assert not np.any(res.coverage[rows[hidden], cols[hidden]] == SEEN)


def test_unseen_base_is_flagged_and_filled(baked):
    size = CFG.bake_size
    # the bottom disc (on the plate) around uv (0.44, 0.14): on the model, seen by no camera
    r = int(round((1 - 0.14) * size))
    c = int(round(0.44 * size))
    assert baked.coverage[r, c] == UNSEEN
    assert np.all(np.isfinite(baked.colour[r, c])) and baked.colour[r, c].max() > 0
    on = baked.coverage > 0
    assert baked.seen_share == pytest.approx(np.mean(baked.coverage[on] == SEEN), abs=1e-6)
    assert 0.6 < baked.seen_share < 0.95


def test_known_light_divided_out():
    # one light from the +X side: the shaded images baked with the light known give the albedo
    ldir = LIGHT_DIR
    lighting = Lighting(ldir[None, :], np.full((1, 3), LIGHT_RADIANCE), np.array([0.0, 0.0, 1.0]))
    views = bake_views(lit=True)
    cfg = TextureConfig(bake_size=256, size=256, shading="lights")
    res = bake_texture(cylinder_mesh(), np.eye(4), views, cfg, lighting)
    rows, cols, truth, z = side_truth_at_texels(cfg.bake_size)
    az = (cols + 0.5) / cfg.bake_size * 2 * math.pi
    n = np.column_stack([np.cos(az), np.sin(az), np.zeros_like(az)])
    lit = (n @ ldir > 0.3) & (z > 3) & (z < HEIGHT - 3) & off_edges(cols, z, cfg.bake_size)
    assert psnr(to_srgb(res.colour[rows[lit], cols[lit]]), to_srgb(truth[lit])) > 40.0
    # without the light known, the same texels keep the shading: far darker where it is low
    plain = bake_texture(cylinder_mesh(), np.eye(4), views, CFG)
    assert psnr(to_srgb(plain.colour[rows[lit], cols[lit]]), to_srgb(truth[lit])) < 20.0


def test_roughness_found_and_the_sheen_taken_out():
    # a glossy label (roughness 0.25) under the known light: the bake finds the roughness from
    # the views' agreement and the albedo comes back; the diffuse model alone leaves the sheen
    lighting = Lighting(LIGHT_DIR[None, :], np.full((1, 3), LIGHT_RADIANCE), np.array([0.0, 0.0, 1.0]))
    views = bake_views(lit=True, roughness=0.25)
    cfg = TextureConfig(bake_size=256, size=256, shading="lights")
    res = bake_texture(cylinder_mesh(), np.eye(4), views, cfg, lighting)
    assert res.roughness == 0.25, res.roughness_spread
    rows, cols, truth, z = side_truth_at_texels(cfg.bake_size)
    az = (cols + 0.5) / cfg.bake_size * 2 * math.pi
    n = np.column_stack([np.cos(az), np.sin(az), np.zeros_like(az)])
    lit = (n @ LIGHT_DIR > 0.3) & (z > 3) & (z < HEIGHT - 3) & off_edges(cols, z, cfg.bake_size)
    with_sheen = psnr(to_srgb(res.colour[rows[lit], cols[lit]]), to_srgb(truth[lit]))
    diffuse = bake_texture(cylinder_mesh(), np.eye(4), views, TextureConfig(bake_size=256, size=256, specular=False),
                           lighting)
    without = psnr(to_srgb(diffuse.colour[rows[lit], cols[lit]]), to_srgb(truth[lit]))
    assert with_sheen > 42.0 and with_sheen > without + 8.0, (with_sheen, without)


def test_chart_atlas_lays_out_any_mesh():
    mesh = trimesh.creation.box((60, 40, 100))
    laid = chart_atlas(mesh, size=256)
    uv = laid.visual.uv
    assert uv.min() >= 0 and uv.max() <= 1
    assert len(laid.faces) == len(mesh.faces)
    assert np.isclose(laid.area, mesh.area)
    surf = texel_surface(laid, 256)
    # the charts do not overlap: the texels' points agree with their faces' planes
    n = laid.face_normals[surf.faces]
    d = np.einsum("ij,ij->i", surf.points - laid.vertices[laid.faces[surf.faces, 0]], n)
    assert np.abs(d).max() < 1e-6
    # one scale for every chart: texel area on the surface the same on every face
    per_face = np.bincount(surf.faces, minlength=len(laid.faces))
    big = laid.area_faces > 500
    density = per_face[big] / laid.area_faces[big]
    assert density.max() / density.min() < 1.3


def test_bad_inputs_give_clear_errors():
    mesh = cylinder_mesh()
    bare = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    with pytest.raises(TextureError, match="no texture coordinates"):
        bake_texture(bare, np.eye(4), bake_views(names=("e15a0", "e15a1")), CFG)
    name, K, R, t = cameras()[0]
    img, mask = _rendered(name, False)
    wrong = BakeView(name, K, np.zeros(5), R, t, 0.0, lambda: (img, mask[:100]))
    with pytest.raises(TextureError, match=f"view {name}: the product mask is 320x100 px but the image is 320x240"):
        bake_texture(mesh, np.eye(4), [wrong], CFG)
    with pytest.raises(PipelineError, match="bake_size"):
        TextureConfig.from_options({"bake_size": 1000})


def test_stage_names_missing_inputs(tmp_path):
    with pytest.raises(StageInputError, match="stage 'model' has not finished"):
        texture_model(tmp_path)


def _job(tmp_path, views_used=None, mask_size=None):
    """A job folder holding what the texture stage reads: a finished model stage (model.json,
    model.obj: the cylinder), a finished reconstruct stage (its masks) and the capture (rig.json,
    images, capture.json), made from the ring's renders."""
    import json

    import cv2
    import rigformat

    job, cap = tmp_path / "job", tmp_path / "job" / "capture"
    (cap / "images").mkdir(parents=True)
    (job / "reconstruct" / "masks").mkdir(parents=True)
    (job / "model").mkdir()
    cams, rviews = [], []
    for name, K, R, t in cameras():
        img, mask = _rendered(name, False)
        cv2.imwrite(str(cap / "images" / f"{name}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        m = mask.astype(np.uint8) * 255
        cv2.imwrite(str(job / "reconstruct" / "masks" / f"{name}.png"), m if mask_size is None else m[:mask_size])
        cams.append(rigformat.Camera(name, "ring", W, H, K, np.zeros(5), R, t))
        rviews.append(rigformat.View(name, name, 0, 0.0, R, t))
    rigformat.write_rig(cap / "rig.json", rigformat.RigDescription(tuple(cams), tuple(rviews)))
    (cap / "capture.json").write_text(json.dumps({"views": [{"name": v.name, "exposure_relative": 1.0} for v in rviews]}))
    trimesh.Trimesh(cylinder_mesh().vertices, cylinder_mesh().faces).export(job / "model" / "model.obj")
    (job / "model" / "model.json").write_text(json.dumps({"archetype": "000000", "parameters": {},
                                                          "pose_in_rig": np.eye(4).tolist(), "outputs": {"obj": "model.obj"}}))
    for stage, results in (("model", {}), ("reconstruct", {"mode": "calibrated", "views_used": views_used or
                                                           [v.name for v in rviews]})):
        (job / stage / "stage.json").write_text(json.dumps({"stage": stage, "results": results, "outputs": {},
                                                            "timings_s": {"total": 0.0}}))
    return job


def test_stage_writes_texture_coverage_and_a_textured_glb_that_carries_the_label(tmp_path):
    import json

    import cv2

    job = _job(tmp_path)
    cfg = TextureConfig(size=512, bake_size=256, shading="none")
    res = texture_model(job, cfg)
    out = job / "texture"
    doc = json.loads((out / "stage.json").read_text())
    # a model without the catalog's layout (box-projection charts): no levels of detail, no cage
    assert doc["outputs"] == {"texture": "texture.png", "coverage": "coverage.png", "textured_glb": "model_textured.glb",
                              "textured_obj": "model.obj", "mtl": "model.mtl", "textured_png": "model.png",
                              "usdz": "model.usdz"}
    assert all((out / name).stat().st_size > 0 for name in doc["outputs"].values())
    assert doc["results"]["textured_glb_bytes"] == (out / "model_textured.glb").stat().st_size
    assert res["layout"] == "charts" and any("box-projection charts" in w for w in doc["warnings"])
    assert 0.6 < res["coverage"] < 0.95 and len(res["views_used"]) == 16
    tex = cv2.cvtColor(cv2.imread(str(out / "texture.png")), cv2.COLOR_BGR2RGB)
    assert tex.shape == (512, 512, 3) and cv2.imread(str(out / "coverage.png"), 0).shape == (512, 512)
    # the GLB read back: its texture, through its own texture coordinates, gives the label where
    # the truth has it (metres, Y up -> mm, Z up)
    from catalog.model import GLTF_FROM_PRODUCT

    glb = trimesh.load(out / "model_textured.glb", force="mesh")
    glb.apply_transform(np.linalg.inv(GLTF_FROM_PRODUCT))
    material = glb.visual.material
    assert res["roughness"] is None and res["material_roughness"] == 0.5   # no lights known: none estimated
    assert material.metallicFactor == 0.0 and material.roughnessFactor == pytest.approx(0.5)
    image = np.asarray(material.baseColorTexture.convert("RGB"))
    surf = texel_surface(glb, image.shape[0])
    p = surf.points
    side = (np.abs(np.hypot(p[:, 0], p[:, 1]) - RADIUS) < 0.5) & (p[:, 2] > 5) & (p[:, 2] < HEIGHT - 5)
    az = np.arctan2(p[side, 1], p[side, 0])
    u = (az / (2 * math.pi)) % 1.0 * CHECKS_U
    v = p[side, 2] / HEIGHT * CHECKS_V
    off = (np.abs(u - np.round(u)) > 0.15) & (np.abs(v - np.round(v)) > 0.15) & (np.abs(az) > 0.05)
    got = image[surf.rows[side][off], surf.cols[side][off]] / 255.0
    truth = to_srgb(truth_side(az[off], p[side, 2][off]))
    value = psnr(got, truth)
    assert value > 40.0, value


def test_stage_input_errors_name_the_file(tmp_path):
    job = _job(tmp_path, mask_size=100)
    with pytest.raises(TextureError, match=r"mask .*e15a0\.png is 320x100 px but view e15a0's camera in rig.json is 320x240"):
        texture_model(job, TextureConfig(size=256, bake_size=256))
    (job / "reconstruct" / "masks" / "e15a1.png").unlink()
    with pytest.raises(StageInputError, match=r"mask .*e15a1\.png is missing: the reconstruct stage wrote no product mask"):
        texture_model(job, TextureConfig(size=256, bake_size=256))
    (job / "model" / "model.json").write_text("{}")
    with pytest.raises(StageInputError, match="no pose_in_rig"):
        texture_model(job)
    assert not (job / "texture").exists()


def test_station_skips_the_stage_without_a_model(tmp_path):
    import json

    from station.stages import PipelineOptions, skip_stage, texture_stage

    skip_stage(tmp_path, "model", "nothing was measured")
    texture_stage(tmp_path, PipelineOptions())
    doc = json.loads((tmp_path / "texture" / "stage.json").read_text())
    assert doc["results"]["skipped"] == "no model was built"
