"""Synthetic calibrated captures for the pipeline tests, independent of the pipeline code.

A ring rig of look-at cameras around a turntable, products from `trimesh.creation`, exact
silhouettes rasterised with cv2.fillPoly, and simple shaded images (backdrop, plate with
ArUco targets, Lambert-shaded product) written in the capture folder contract.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import trimesh

RINGS = {"low": (12.0, 1), "mid": (30.0, 1), "high": (55.0, 1), "top": (80.0, 1)}


def look_at(center: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    f = target - center
    f = f / np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-9:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    R = np.stack([right, down, f])
    return R, -R @ center


def rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_rig(
    n_turntable: int = 8,
    rings: tuple[str, ...] = ("low", "mid", "high", "top"),
    width: int = 640,
    height: int = 480,
    distance: float = 650.0,
    focal: float = 820.0,
    target_z: float = 90.0,
) -> dict:
    cameras = []
    for i, ring in enumerate(rings):
        elev = np.radians(RINGS[ring][0])
        # Spread the cameras' azimuths evenly between turntable steps.
        az = np.radians(-90.0 + 360.0 / n_turntable * i / len(rings))
        C = np.array([distance * np.cos(elev) * np.cos(az), distance * np.cos(elev) * np.sin(az), target_z + distance * np.sin(elev)])
        R, t = look_at(C, np.array([0.0, 0.0, target_z * (1 - 0.5 * np.sin(elev))]))
        cameras.append({
            "id": f"c{i:02d}", "ring": ring, "width": width, "height": height,
            "K": [[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]],
            "dist": [0.0, 0.0, 0.0, 0.0, 0.0], "R": R.tolist(), "t": t.tolist(),
        })
    angles = [360.0 * k / n_turntable for k in range(n_turntable)]
    markers = []
    for k in range(8):
        a = np.radians(22.5 + 45 * k)
        cx, cy, s = 170 * np.cos(a), 170 * np.sin(a), 30.0
        markers.append({"id": k, "corners": [[cx - s / 2, cy + s / 2, 0.0], [cx + s / 2, cy + s / 2, 0.0],
                                             [cx + s / 2, cy - s / 2, 0.0], [cx - s / 2, cy - s / 2, 0.0]]})
    views = []
    for cam in cameras:
        for p, a in enumerate(angles):
            views.append({
                "name": f"{cam['id']}_t{p:02d}", "camera": cam["id"], "turntable_index": p, "turntable_deg": a,
                "R": (np.asarray(cam["R"]) @ rz(a)).tolist(), "t": cam["t"], "image": f"images/{cam['id']}_t{p:02d}.png",
            })
    return {
        "version": 1, "units": "mm", "cameras": cameras,
        "turntable": {"axis": [0, 0, 1], "origin": [0, 0, 0], "angles_deg": angles},
        "plate": {"diameter": 400.0, "backdrop": "grey",
                  "targets": {"type": "aruco", "dictionary": "DICT_4X4_50", "marker_size": 30.0, "markers": markers}},
        "views": views,
    }


def project(view: dict, cams: dict, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    K = np.asarray(cams[view["camera"]]["K"])
    Xc = X @ np.asarray(view["R"]).T + np.asarray(view["t"])
    uv = Xc[:, :2] / Xc[:, 2:3]
    return uv @ K[:2, :2].T + K[:2, 2], Xc[:, 2]


def exact_mask(view: dict, cams: dict, mesh: trimesh.Trimesh) -> np.ndarray:
    """(h, w) uint8 0/255: pixels whose centre the projected mesh covers."""
    cam = cams[view["camera"]]
    from pipeline.views.raster import coverage

    uv, _ = project(view, cams, mesh.vertices)
    return coverage(uv, mesh.faces, (cam["height"], cam["width"])).astype(np.uint8) * 255


def render(view: dict, cams: dict, mesh: trimesh.Trimesh, rig: dict, color=(200, 60, 40)) -> tuple[np.ndarray, np.ndarray]:
    """(RGB image, exact mask) of one view: backdrop, plate with targets, shaded product."""
    cam = cams[view["camera"]]
    h, w = cam["height"], cam["width"]
    yy = np.linspace(0, 1, h)[:, None, None]
    img = (np.array([70, 75, 85]) * (1 - 0.2 * yy) + np.zeros((h, w, 3))).astype(np.uint8)
    ang = np.linspace(0, 2 * np.pi, 180, endpoint=False)
    r = rig["plate"]["diameter"] / 2
    disc = np.stack([r * np.cos(ang), r * np.sin(ang), np.zeros_like(ang)], 1)
    uv, _ = project(view, cams, disc)
    cv2.fillPoly(img, [np.round(uv * 16).astype(np.int32)], (225, 225, 220), cv2.LINE_AA, shift=4)
    dic = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    for mk in rig["plate"]["targets"]["markers"]:
        tile = cv2.aruco.generateImageMarker(dic, mk["id"], 120, borderBits=1)
        tile = cv2.copyMakeBorder(tile, 20, 20, 20, 20, cv2.BORDER_CONSTANT, value=255)
        c3 = np.asarray(mk["corners"], float)
        # Marker corners sit 20 px inside the tile's corners.
        s = 120 / 160
        ctr = c3.mean(axis=0)
        outer = ctr + (c3 - ctr) / s
        dst, _ = project(view, cams, outer)
        src = np.array([[0, 0], [159, 0], [159, 159], [0, 159]], np.float32)
        H = cv2.getPerspectiveTransform(src, dst.astype(np.float32))
        warped = cv2.warpPerspective(tile, H, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
        cover = cv2.warpPerspective(np.full_like(tile, 255), H, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
        a = cover[..., None] / 255.0
        img = (img * (1 - a) + warped[..., None] * a).astype(np.uint8)
    if mesh is None:  # an empty plate
        return img, np.zeros((h, w), np.uint8)
    mask = exact_mask(view, cams, mesh)
    # Lambert shading of the product per face, painted far to near.
    R = np.asarray(view["R"])
    light = R.T @ np.array([0.3, -0.6, -0.75])
    light /= np.linalg.norm(light)
    uv, z = project(view, cams, mesh.vertices)
    order = np.argsort(-z[mesh.faces].mean(axis=1))
    shade = 0.35 + 0.65 * np.clip(mesh.face_normals @ light, 0, 1)
    pts = np.round(uv * 256).astype(np.int32)[mesh.faces]
    prod = np.zeros_like(img)
    col = np.asarray(color, float)
    for f in order:
        cv2.fillConvexPoly(prod, pts[f], tuple(float(c) for c in col * shade[f]), cv2.LINE_8, shift=8)
    img[mask > 0] = prod[mask > 0]
    return img, mask


def write_capture(root: Path, mesh_rig: trimesh.Trimesh, rig: dict, images: bool = True, color=(200, 60, 40)) -> dict:
    """Write a capture folder for ``mesh_rig`` (rig frame, mm): rig.json, images/, truth/masks/."""
    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "truth" / "masks").mkdir(parents=True, exist_ok=True)
    cams = {c["id"]: c for c in rig["cameras"]}
    for v in rig["views"]:
        if images:
            img, mask = render(v, cams, mesh_rig, rig, color)
            cv2.imwrite(str(root / v["image"]), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        else:
            mask = exact_mask(v, cams, mesh_rig) if mesh_rig is not None else np.zeros((cams[v["camera"]]["height"], cams[v["camera"]]["width"]), np.uint8)
            cv2.imwrite(str(root / v["image"]), np.dstack([mask] * 3))
        cv2.imwrite(str(root / "truth" / "masks" / f"{v['name']}.png"), mask)
    (root / "rig.json").write_text(json.dumps(rig))
    (root / "capture.json").write_text(json.dumps({"product": "synthetic", "views": [v["name"] for v in rig["views"]]}))
    if mesh_rig is not None:
        mesh_rig.export(root / "truth" / "mesh.ply")
    return rig


def place(mesh: trimesh.Trimesh, yaw_deg: float = 0.0, dx: float = 0.0, dy: float = 0.0) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Product-frame mesh -> (rig-frame mesh, 4x4 pose product -> rig)."""
    pose = np.eye(4)
    pose[:3, :3] = rz(yaw_deg)
    pose[:3, 3] = [dx, dy, 0.0]
    m = mesh.copy()
    m.apply_transform(pose)
    return m, pose


def on_plate(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Shift a mesh so its base is on z = 0 and its footprint box is centred on the Z axis."""
    m = mesh.copy()
    lo, hi = m.bounds
    m.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    return m


def surface_distance(a: trimesh.Trimesh, b: trimesh.Trimesh, n: int = 20000, seed: int = 0) -> np.ndarray:
    """Distances (mm) from ``n`` points sampled on ``a`` to the surface of ``b``."""
    import igl

    pts, _ = trimesh.sample.sample_surface_even(a, n, seed=seed) if False else trimesh.sample.sample_surface(a, n, seed=seed)
    d2, _, _ = igl.point_mesh_squared_distance(np.asarray(pts, float), np.asarray(b.vertices, float), np.asarray(b.faces, np.int64))
    return np.sqrt(d2)
