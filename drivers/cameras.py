"""Real camera backends: a hot folder (tethering software drops files) and OpenCV VideoCapture.

The simulated backend is ``sim.cameras.SimCamera``.
"""
from __future__ import annotations

import fnmatch
import os
import time
from pathlib import Path

import numpy as np

from drivers.errors import CameraTimeout, ConfigError, DeviceAborted, DeviceNotFound
from drivers.interfaces import Camera, Frame, Identity, Shot

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


def _decode_rgb(path: Path) -> np.ndarray | None:
    """The image at ``path`` as RGB, or None while it is incomplete or unreadable."""
    import cv2

    try:
        data = np.frombuffer(path.read_bytes(), np.uint8)
    except OSError:
        return None
    if data.size == 0:
        return None
    prev = cv2.getLogLevel() if hasattr(cv2, "getLogLevel") else None
    if prev is not None:
        cv2.setLogLevel(0)
    try:
        img = cv2.imdecode(data, cv2.IMREAD_COLOR)
    finally:
        if prev is not None:
            cv2.setLogLevel(prev)
    return None if img is None else np.ascontiguousarray(img[:, :, ::-1])


class HotFolderCamera(Camera):
    """A camera whose images arrive as files in a folder.

    After `arm`, `collect` takes the first new file whose name matches ``pattern`` (``{id}`` is
    replaced by the camera id; default ``{id}_*``), whose modification time is not older than
    the arm time minus ``clock_skew_s``, and whose size has stopped changing. Files taken are
    remembered and never delivered twice.
    """

    def __init__(self, folder: str | Path, camera_id: str, pattern: str = "{id}_*", trigger_channel: int | None = None,
                 clock_skew_s: float = 0.5, poll_s: float = 0.01, name: str | None = None):
        super().__init__(camera_id, trigger_channel, name)
        self.folder = Path(folder)
        self.pattern = pattern.replace("{id}", camera_id)
        self.clock_skew_s = float(clock_skew_s)
        self.poll_s = float(poll_s)
        self._taken: set[str] = set()
        self._before: set[str] = set()

    def _do_identity(self) -> Identity:
        if not self.folder.is_dir():
            raise DeviceNotFound(self.name, f"hot folder {self.folder} does not exist")
        return Identity(self.kind, "hot folder", self.camera_id, "-", str(self.folder))

    def _candidates(self) -> list[str]:
        try:
            names = os.listdir(self.folder)
        except FileNotFoundError:
            raise DeviceNotFound(self.name, f"hot folder {self.folder} does not exist") from None
        return sorted(n for n in names if fnmatch.fnmatch(n, self.pattern) and n.lower().endswith(IMAGE_SUFFIXES))

    def _do_arm(self, shot: Shot) -> None:
        # files already there belong to earlier shots
        self._before = set(self._candidates())

    def _do_collect(self, shot: Shot, timeout: float) -> Frame:
        deadline = time.monotonic() + timeout
        sizes: dict[str, int] = {}
        while True:
            for n in self._candidates():
                if n in self._taken or n in self._before:
                    continue
                p = self.folder / n
                try:
                    st = p.stat()
                except FileNotFoundError:
                    continue
                if st.st_mtime < shot.t_armed - self.clock_skew_s:
                    continue
                if sizes.get(n) != st.st_size or st.st_size == 0:   # still being written
                    sizes[n] = st.st_size
                    continue
                img = _decode_rgb(p)
                if img is None:          # partly written (tethering software still copying)
                    sizes.pop(n, None)
                    continue
                self._taken.add(n)
                return Frame(img, st.st_mtime, None, str(p))
            if self._cancelled.is_set():
                raise DeviceAborted(self.name, f"view {shot.view} not collected: the shot was cancelled")
            if time.monotonic() > deadline:
                raise CameraTimeout(self.name, f"no image matching {self.pattern!r} arrived in {self.folder} "
                                    f"within {timeout:.3g} s of view {shot.view}")
            time.sleep(self.poll_s)


class OpenCVCamera(Camera):
    """A UVC/USB camera (or any source cv2.VideoCapture opens: index, device path, file, URL).

    UVC cameras have no trigger input: `arm` drops buffered frames, `collect` returns the
    next frame read after the fire.
    """

    def __init__(self, source: int | str, camera_id: str, trigger_channel: int | None = None,
                 width: int | None = None, height: int | None = None, flush_frames: int = 0,
                 name: str | None = None):
        super().__init__(camera_id, trigger_channel, name)
        self.source = source
        self.width, self.height = width, height
        self.flush_frames = int(flush_frames)
        self._cap = None

    def _open(self):
        import cv2

        if self._cap is None:
            if isinstance(self.source, str) and not self.source.isdigit() and "://" not in self.source \
                    and "%" not in self.source and not os.path.exists(self.source):
                raise DeviceNotFound(self.name, f"video source {self.source!r} does not exist")
            src = int(self.source) if isinstance(self.source, str) and self.source.isdigit() else self.source
            cap = cv2.VideoCapture(src)
            if not cap.isOpened():
                cap.release()
                raise DeviceNotFound(self.name, f"cv2.VideoCapture could not open {self.source!r}")
            if self.width:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            if self.height:
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            try:
                cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
            except cv2.error:
                pass
            self._cap = cap
        return self._cap

    def _do_identity(self) -> Identity:
        import cv2

        cap = self._open()
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        return Identity(self.kind, f"VideoCapture {cap.getBackendName()} {w}x{h}", self.camera_id, "-", str(self.source))

    def _do_arm(self, shot: Shot) -> None:
        cap = self._open()
        for _ in range(self.flush_frames):
            cap.grab()

    def _do_collect(self, shot: Shot, timeout: float) -> Frame:
        cap = self._open()
        deadline = time.monotonic() + timeout
        while True:
            ok, img = cap.read()
            if ok and img is not None:
                if img.ndim == 2:
                    img = np.repeat(img[:, :, None], 3, axis=2)
                return Frame(np.ascontiguousarray(img[:, :, ::-1]), time.time(), self._do_get_exposure(), str(self.source))
            if self._cancelled.is_set():
                raise DeviceAborted(self.name, f"view {shot.view} not collected: the shot was cancelled")
            if time.monotonic() > deadline:
                raise CameraTimeout(self.name, f"no frame from {self.source!r} within {timeout:.3g} s of view {shot.view}")
            time.sleep(0.01)

    def _do_get_exposure(self) -> int | None:
        import cv2

        if self._cap is None:
            return None
        v = self._cap.get(cv2.CAP_PROP_EXPOSURE)
        return int(v) if v and v > 0 else None

    def _do_set_exposure(self, us: int) -> None:
        import cv2

        if not self._open().set(cv2.CAP_PROP_EXPOSURE, float(us)):
            raise ConfigError(self.name, f"source {self.source!r} does not accept an exposure setting")

    def _do_close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
