"""Reading a capture folder (images/, rig.json, optional background/) into calibrated views.

Cameras follow OpenCV: x_cam = R X + t with X in the rig frame (mm), pixel centres at
integer coordinates, distortion (k1, k2, p1, p2, k3). ``rig.json`` is read and checked by
`rigformat.read_rig`; a view is its camera (`rigformat.Pinhole`) at the view's turntable angle.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.errors import CaptureFolderError, ImageError
from rigformat import Pinhole, RigDescription, RigFileError, read_rig

#: Sub-folder of a capture with the empty rig's images, one per view, named as the views
#: (taken when the rig was calibrated: the plate without a product, same cameras, turntable
#: positions and lights).
BACKGROUND_DIR = "background"


@dataclass
class View(Pinhole):
    """One calibrated image of a capture: its camera's intrinsics with the view's pose
    (``centre``, ``to_camera`` and ``project`` are `rigformat.Pinhole`'s)."""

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
    rig: RigDescription | None = None
    """rig.json as read (`rigformat.read_rig`)."""

    def view(self, name: str) -> View:
        for v in self.views:
            if v.name == name:
                return v
        raise CaptureFolderError(f"view '{name}' is not in {self.root / 'rig.json'}")


#: Plate diameter of a rig.json that gives none, mm.
DEFAULT_PLATE_DIAMETER = 400.0


def load_capture(root: Path) -> Capture:
    """Read ``root/rig.json`` and check that every view's image exists.

    Raises `CaptureFolderError` naming the file and field when the folder does not match the
    capture contract (rig.json as `rigformat.read_rig` checks it). Images are read lazily
    (`View.read_image`).
    """
    root = Path(root)
    if not root.is_dir():
        raise CaptureFolderError(f"capture folder {root} does not exist")
    rig_path = root / "rig.json"
    if not rig_path.is_file():
        raise CaptureFolderError(f"{rig_path} is missing: a capture folder holds images/, rig.json and capture.json")
    try:
        rig = read_rig(rig_path)
    except RigFileError as exc:
        raise CaptureFolderError(str(exc)) from exc
    if not rig.views:
        raise CaptureFolderError(f"{rig_path}: no views, expected a list under 'views'")
    cams = {c.id: c for c in rig.cameras}
    views: list[View] = []
    for v in rig.views:
        cam = cams[v.camera]
        image = root / v.image_path
        if not image.is_file():
            raise ImageError(f"image {image} of view {v.name} is missing: the images do not match rig.json")
        background = root / BACKGROUND_DIR / f"{v.name}.png"
        views.append(
            View(
                name=v.name,
                camera=cam.id,
                ring=cam.ring,
                width=cam.width,
                height=cam.height,
                K=cam.K.copy(),
                dist=cam.dist.copy(),
                R=v.R.copy(),
                t=v.t.copy(),
                turntable_deg=v.turntable_deg,
                image_path=image,
                background_path=background if background.is_file() else None,
            )
        )
    plate = rig.plate
    targets = plate.targets if plate is not None else None
    return Capture(
        root=root,
        views=views,
        plate_diameter=DEFAULT_PLATE_DIAMETER if plate is None or plate.diameter is None else plate.diameter,
        markers=[{"id": m.id, "corners": m.corners.copy()} for m in (targets.markers if targets else ())],
        aruco_dictionary=targets.dictionary if targets else None,
        marker_size=targets.marker_size if targets else None,
        rig=rig,
    )
