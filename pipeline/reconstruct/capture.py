"""Reading a capture folder (images/, rig.json, optional background/) into calibrated views.

Cameras follow OpenCV: x_cam = R X + t with X in the rig frame (mm), pixel centres at
integer coordinates, distortion (k1, k2, p1, p2, k3).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.errors import CaptureError, ImageError

#: Sub-folder of a capture with the empty rig's images, one per view, named as the views
#: (taken when the rig was calibrated: the plate without a product, same cameras, turntable
#: positions and lights).
BACKGROUND_DIR = "background"


@dataclass
class View:
    """One calibrated image of a capture."""

    name: str
    camera: str
    ring: str
    width: int
    height: int
    K: np.ndarray
    """(3, 3) float, pixels."""
    dist: np.ndarray
    """(5,) float: k1, k2, p1, p2, k3."""
    R: np.ndarray
    """(3, 3) float: rig frame -> camera rotation at this view's turntable angle."""
    t: np.ndarray
    """(3,) float, mm."""
    turntable_deg: float
    image_path: Path
    background_path: Path | None = None
    """The empty rig seen by this view (``background/<name>.png``), when the capture has one."""

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in the rig frame, mm."""
        return -self.R.T @ self.t

    @property
    def focal(self) -> float:
        return float(0.5 * (self.K[0, 0] + self.K[1, 1]))

    def scaled(self, s: float) -> "View":
        """The same view with its image resampled by ``s`` (intrinsics scaled, pixel centres kept:
        the principal point moves to ``(c + 0.5) s - 0.5``)."""
        if s == 1:
            return self
        K = self.K.copy()
        K[:2] *= s
        K[0, 2] = (self.K[0, 2] + 0.5) * s - 0.5
        K[1, 2] = (self.K[1, 2] + 0.5) * s - 0.5
        return replace(self, width=int(round(self.width * s)), height=int(round(self.height * s)), K=K)

    def to_camera(self, X: np.ndarray) -> np.ndarray:
        """(n, 3) rig-frame points -> (n, 3) camera-frame points."""
        return X @ self.R.T + self.t

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) rig-frame points -> ((n, 2) pixel coordinates, (n,) depth in mm).

        Distortion applied; points behind the camera get NaN pixels.
        """
        Xc = self.to_camera(np.asarray(X, dtype=np.float64).reshape(-1, 3))
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = Xc[:, 0] / z
            y = Xc[:, 1] / z
        k1, k2, p1, p2, k3 = (list(self.dist) + [0.0] * 5)[:5]
        if k1 or k2 or p1 or p2 or k3:
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x, y = xd, yd
        K = self.K
        uv = np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=1)
        uv[z <= 1e-9] = np.nan
        return uv, z

    def read_image(self) -> np.ndarray:
        """The view's image as (h, w, 3) uint8 RGB (read-only: see `FRAMES`); `ImageError` when
        empty, unreadable or mis-sized."""
        return FRAMES.read(self.image_path, (self.width, self.height))

    def read_background(self) -> np.ndarray | None:
        """The view's empty-rig image as (h, w, 3) uint8 RGB (read-only: shared with later
        captures of the same rig, see `ImageCache`), or None when the capture has none."""
        if self.background_path is None:
            return None
        return BACKGROUNDS.read(self.background_path, (self.width, self.height))


class ImageCache:
    """Decoded images, keyed by their files' content.

    Every capture of a rig carries the same empty-rig images until the rig is calibrated again
    (`BACKGROUNDS`); the capture's own images are decoded once per job although the stages
    after the capture read them again, and the camera that took them already held them
    decoded (`FRAMES`, filled by `put`). Keyed by the SHA-256 of the file's bytes (reading
    and hashing a PNG costs about a twentieth of decoding it), so a changed file is never
    served stale: the files stay the only record, the cache only saves decoding them. At most
    ``max_bytes`` of images are kept, the least recently used dropped first. Images served
    are read-only (shared by every reader)."""

    def __init__(self, max_bytes: int = 768 << 20):
        import threading
        from collections import OrderedDict

        self.max_bytes = max_bytes
        self._items: "OrderedDict[bytes, np.ndarray]" = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    @staticmethod
    def _key(data: bytes) -> bytes:
        import hashlib

        return hashlib.sha256(data).digest()  # hardware-accelerated: 1.2 GB/s here, blake2b 0.5

    def _get(self, key: bytes) -> np.ndarray | None:
        with self._lock:
            img = self._items.get(key)
            if img is None:
                self.misses += 1
            else:
                self._items.move_to_end(key)
                self.hits += 1
            return img

    def _keep(self, key: bytes, img: np.ndarray) -> None:
        with self._lock:
            if key not in self._items:
                self._items[key] = img
                self._bytes += img.nbytes
            while self._bytes > self.max_bytes and len(self._items) > 1:
                _, old = self._items.popitem(last=False)
                self._bytes -= old.nbytes

    def read(self, path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
        """The image file at ``path`` as (h, w, 3) uint8 RGB, decoded only when the cache does
        not hold its content; `ImageError` as `read_rgb`."""
        data = _read_bytes(Path(path))
        key = self._key(data)
        img = self._get(key)
        if img is None:
            img = _decode_rgb(Path(path), data)
            img.setflags(write=False)
            self._keep(key, img)
        _check_size(Path(path), img, size)
        return img

    def put(self, path: Path, rgb: np.ndarray) -> None:
        """Keep ``rgb`` as the decoded content of the image file just written to ``path`` (a
        camera's frame, written losslessly): later reads of that file skip the decoding. The
        file is read back and hashed, so the entry is keyed by what was written; a file that
        changes later misses the cache."""
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"a frame for {path} must be (h, w, 3) uint8 RGB, got {rgb.dtype} {rgb.shape}")
        img = rgb.copy()
        img.setflags(write=False)
        self._keep(self._key(_read_bytes(Path(path))), img)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._bytes = 0


def _read_bytes(path: Path) -> bytes:
    if not path.is_file():
        raise ImageError(f"image {path} is missing (listed in rig.json)")
    data = path.read_bytes()
    if not data:
        raise ImageError(f"image {path} is empty (0 bytes), expected an 8-bit RGB PNG")
    return data


def _decode_rgb(path: Path, data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB)  # decoded straight to RGB
    if img is None:
        raise ImageError(f"image {path} is not a readable image, expected an 8-bit RGB PNG")
    return img


def _check_size(path: Path, img: np.ndarray, size: tuple[int, int] | None) -> None:
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise ImageError(
            f"image {path} is {img.shape[1]}x{img.shape[0]} px but its camera in rig.json is "
            f"{size[0]}x{size[1]} px: the images do not match rig.json"
        )


#: The process's cache of empty-rig images.
BACKGROUNDS = ImageCache(768 << 20)
#: The process's cache of capture images: filled by the capture (`ImageCache.put`) where it runs
#: in the same process, and by the first stage that reads them; about two captures of the
#: default rig (75 views of 1280 x 960).
FRAMES = ImageCache(640 << 20)


def read_rgb(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """An image file as (h, w, 3) uint8 RGB; `ImageError` when missing, empty, unreadable or
    not ``size`` (w, h)."""
    path = Path(path)
    img = _decode_rgb(path, _read_bytes(path))
    _check_size(path, img, size)
    return img


@dataclass
class Capture:
    """A capture folder: its calibrated views and the plate."""

    root: Path
    views: list[View]
    plate_diameter: float
    markers: list[dict[str, Any]] = field(default_factory=list)
    """Plate targets: ``{"id": int, "corners": (4, 3) mm}`` in cv2.aruco corner order."""
    aruco_dictionary: str | None = None
    marker_size: float | None = None
    rig: dict[str, Any] = field(default_factory=dict)
    """rig.json as read."""

    def view(self, name: str) -> View:
        for v in self.views:
            if v.name == name:
                return v
        raise CaptureError(f"view '{name}' is not in {self.root / 'rig.json'}")


def _mat(value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CaptureError(f"rig.json: {what} is not numeric: {exc}") from exc
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise CaptureError(f"rig.json: {what} has shape {arr.shape}, expected {shape} of finite numbers")
    return arr


def load_capture(root: Path) -> Capture:
    """Read ``root/rig.json`` and check that every view's image exists.

    Raises `CaptureError` naming the file and field when the folder does not match the
    capture contract. Images are read lazily (`View.read_image`).
    """
    root = Path(root)
    if not root.is_dir():
        raise CaptureError(f"capture folder {root} does not exist")
    rig_path = root / "rig.json"
    if not rig_path.is_file():
        raise CaptureError(f"{rig_path} is missing: a capture folder holds images/, rig.json and capture.json")
    try:
        rig = json.loads(rig_path.read_text())
    except (OSError, ValueError) as exc:
        raise CaptureError(f"{rig_path} is not readable JSON: {exc}") from exc
    if rig.get("units", "mm") != "mm":
        raise CaptureError(f"{rig_path}: units is {rig.get('units')!r}, expected 'mm'")
    cams: dict[str, dict[str, Any]] = {}
    for i, c in enumerate(rig.get("cameras") or []):
        cid = c.get("id")
        if not cid:
            raise CaptureError(f"{rig_path}: cameras[{i}] has no id")
        cams[cid] = c
    if not cams:
        raise CaptureError(f"{rig_path}: no cameras, expected a list under 'cameras'")
    raw_views = rig.get("views") or []
    if not raw_views:
        raise CaptureError(f"{rig_path}: no views, expected a list under 'views'")
    views: list[View] = []
    for i, v in enumerate(raw_views):
        name = v.get("name", f"views[{i}]")
        cam = cams.get(v.get("camera"))
        if cam is None:
            raise CaptureError(f"{rig_path}: view {name} names camera {v.get('camera')!r}, not in cameras ({', '.join(cams)})")
        image = root / v.get("image", f"images/{name}.png")
        if not image.is_file():
            raise ImageError(f"image {image} of view {name} is missing: the images do not match rig.json")
        dist = np.asarray(cam.get("dist", [0, 0, 0, 0, 0]), dtype=np.float64).ravel()
        views.append(
            View(
                name=name,
                camera=cam["id"],
                ring=str(cam.get("ring", "")),
                width=int(cam["width"]),
                height=int(cam["height"]),
                K=_mat(cam["K"], (3, 3), f"camera {cam['id']} K"),
                dist=np.concatenate([dist, np.zeros(max(0, 5 - dist.size))])[:5],
                R=_mat(v["R"], (3, 3), f"view {name} R"),
                t=_mat(v["t"], (3,), f"view {name} t"),
                turntable_deg=float(v.get("turntable_deg", 0.0)),
                image_path=image,
                background_path=(root / BACKGROUND_DIR / f"{name}.png") if (root / BACKGROUND_DIR / f"{name}.png").is_file() else None,
            )
        )
    plate = rig.get("plate") or {}
    targets = plate.get("targets") or {}
    markers = [
        {"id": int(m["id"]), "corners": _mat(m["corners"], (4, 3), f"plate marker {m.get('id')} corners")}
        for m in targets.get("markers") or []
    ]
    return Capture(
        root=root,
        views=views,
        plate_diameter=float(plate.get("diameter", 400.0)),
        markers=markers,
        aruco_dictionary=targets.get("dictionary"),
        marker_size=targets.get("marker_size"),
        rig=rig,
    )
