"""Checked unpacking of an uploaded capture archive (zip or tar, optionally gzip/bz2/xz).

Refused, with nothing left behind: an archive over the size limit (413); a member whose path
is absolute, climbs out with ``..``, or is a link, device or fifo (400); more members or more
unpacked bytes than allowed (413); a folder without ``rig.json`` or ``images/`` (422); a
file under ``images/`` that does not decode as an 8-bit RGB image (422); an image larger
than ``max_image_px`` pixels, or images larger than ``max_capture_px`` in all (413: the
sizes are read from the image headers before any image is decoded, so a small file that
would decode to gigabytes is refused without decoding it); a ``rig.json`` or ``capture.json``
that is not JSON, or a ``rig.json`` that `rigformat.parse_rig` refuses (422, naming the field).
A single top folder around the capture is removed.
"""
from __future__ import annotations

import json
import shutil
import struct
import tarfile
import warnings
import zipfile
from pathlib import Path, PurePosixPath

from rigformat import RigFileError, parse_rig
from station.errors import UploadError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
#: Defaults of the settings ``max_image_megapixels`` and ``max_capture_megapixels``, in pixels.
MAX_IMAGE_PX = 100_000_000
MAX_CAPTURE_PX = 4_000_000_000


def _safe_name(name: str) -> PurePosixPath:
    """The member's relative path, or `UploadError` when it could leave the target folder."""
    raw = name.replace("\\", "/")
    p = PurePosixPath(raw)
    if not raw or p.is_absolute() or raw.startswith("/") or (len(raw) > 1 and raw[1] == ":"):
        raise UploadError(f"archive member {name!r} has an absolute path; expected paths inside the capture folder")
    parts = [x for x in p.parts if x not in ("", ".")]
    if any(x == ".." for x in parts):
        raise UploadError(f"archive member {name!r} climbs out of the capture folder ('..'); refused")
    if any("\x00" in x for x in parts):
        raise UploadError(f"archive member {name!r} has a NUL in its name")
    return PurePosixPath(*parts) if parts else PurePosixPath(".")


def _members_zip(zf: zipfile.ZipFile):
    for info in zf.infolist():
        mode = (info.external_attr >> 16) & 0o170000
        if mode and mode not in (0o100000, 0o040000):   # symlink, device, ...
            raise UploadError(f"archive member {info.filename!r} is not a regular file or folder (links are refused)")
        yield info.filename, info.is_dir(), info.file_size, lambda info=info: zf.open(info)


def _members_tar(tf: tarfile.TarFile):
    for m in tf:
        if not (m.isfile() or m.isdir()):
            raise UploadError(f"archive member {m.name!r} is a {'link' if m.issym() or m.islnk() else 'special file'}; "
                              "only regular files and folders are accepted")
        yield m.name, m.isdir(), m.size, lambda m=m: tf.extractfile(m)


def unpack(archive: Path, dest: Path, max_unpacked: int, max_members: int, *,
           max_image_px: int = MAX_IMAGE_PX, max_capture_px: int = MAX_CAPTURE_PX) -> Path:
    """Unpack ``archive`` into the new folder ``dest`` with every check; returns the capture root."""
    dest.mkdir(parents=True)
    try:
        if zipfile.is_zipfile(archive):
            with zipfile.ZipFile(archive) as zf:
                _extract(_members_zip(zf), dest, max_unpacked, max_members)
        else:
            try:
                tf = tarfile.open(archive, "r:*")
            except (tarfile.TarError, OSError):
                raise UploadError("the upload is neither a zip nor a tar archive", 415) from None
            with tf:
                _extract(_members_tar(tf), dest, max_unpacked, max_members)
        root = _capture_root(dest)
        check_capture(root, max_image_px, max_capture_px)
        return root
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError) as exc:
        shutil.rmtree(dest, ignore_errors=True)
        raise UploadError(f"the archive is damaged: {exc}") from None
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise


def _extract(members, dest: Path, max_unpacked: int, max_members: int) -> None:
    total = 0
    root = dest.resolve()
    for count, (name, is_dir, size, opener) in enumerate(members, 1):
        if count > max_members:
            raise UploadError(f"the archive holds more than {max_members} members", 413)
        rel = _safe_name(name)
        target = (dest / rel).resolve()
        if target != root and root not in target.parents:
            raise UploadError(f"archive member {name!r} would be written outside the capture folder")
        if is_dir:
            target.mkdir(parents=True, exist_ok=True)
            continue
        total += max(0, int(size))
        if total > max_unpacked:
            raise UploadError(f"the archive unpacks to more than {max_unpacked // 2**20} MiB", 413)
        target.parent.mkdir(parents=True, exist_ok=True)
        written = 0
        with opener() as src, open(target, "wb") as out:
            while chunk := src.read(1 << 20):
                written += len(chunk)
                if total - size + written > max_unpacked:   # a header that lies about the size
                    raise UploadError(f"the archive unpacks to more than {max_unpacked // 2**20} MiB", 413)
                out.write(chunk)


def _capture_root(dest: Path) -> Path:
    if (dest / "rig.json").is_file() or (dest / "images").is_dir():
        return dest
    entries = [p for p in dest.iterdir() if not p.name.startswith(("__MACOSX", "."))]
    if len(entries) == 1 and entries[0].is_dir():
        return entries[0]
    return dest


def check_capture(root: Path, max_image_px: int = MAX_IMAGE_PX, max_capture_px: int = MAX_CAPTURE_PX) -> None:
    """A capture folder (capture folder contract): ``rig.json``, ``images/`` of decodable images
    within the pixel limits (checked on every header before the first image is decoded)."""
    import cv2
    import numpy as np

    if not (root / "rig.json").is_file():
        raise UploadError("the capture has no rig.json (the rig calibration); expected it at the top of the archive", 422)
    docs = {}
    for name in ("rig.json", "capture.json"):
        if (root / name).is_file():
            try:
                docs[name] = json.loads((root / name).read_text())
            except (ValueError, UnicodeDecodeError) as exc:
                raise UploadError(f"{name} is not valid JSON: {exc}", 422) from None
    try:
        parse_rig(docs["rig.json"], "rig.json")   # named as the archive has it, not by the server's path
    except RigFileError as exc:
        raise UploadError(str(exc), 422) from None
    images = root / "images"
    files = sorted(p for p in images.rglob("*") if p.is_file()) if images.is_dir() else []
    if not files:
        raise UploadError("the capture has no images/ folder with images", 422)
    total = 0
    for p in files:
        rel = p.relative_to(root)
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            raise UploadError(f"{rel} is not an image file (expected {', '.join(IMAGE_SUFFIXES)})", 422)
        size = image_size(p, max_image_px)
        if size is None:
            raise UploadError(f"{rel} does not decode as an image (no image header)", 422)
        w, h = size
        if w * h > max_image_px:
            raise UploadError(f"{rel} is {w}x{h} pixels ({w * h / 1e6:g} megapixels); the limit is "
                              f"{max_image_px / 1e6:g} megapixels per image (max_image_megapixels)", 413)
        total += w * h
        if total > max_capture_px:
            raise UploadError(f"the capture's images are more than {max_capture_px / 1e6:g} megapixels in all "
                              f"(max_capture_megapixels; reached at {rel})", 413)
    for p in files:
        rel = p.relative_to(root)
        img = cv2.imdecode(np.fromfile(str(p), np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim not in (2, 3) or img.size == 0:
            raise UploadError(f"{rel} does not decode as an image", 422)
        if img.dtype != np.uint8:
            raise UploadError(f"{rel} is {img.dtype}; expected an 8-bit image", 422)


def image_size(path: Path, max_px: int = MAX_IMAGE_PX) -> tuple[int, int] | None:
    """(width, height) from the image's header, without decoding it; None when it has none.

    PNG (IHDR) and JPEG (the SOF segment) are read here; other formats by Pillow's header
    parsers (which decode nothing either). An image Pillow itself deems a decompression bomb
    gives a size over ``max_px``.
    """
    with open(path, "rb") as f:
        head = f.read(32)
        if head.startswith(b"\x89PNG\r\n\x1a\n"):
            if len(head) < 24 or head[12:16] != b"IHDR":
                return None
            return struct.unpack(">II", head[16:24])
        if head.startswith(b"\xff\xd8"):
            return _jpeg_size(f)
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                return im.size
    except Image.DecompressionBombError:
        return max_px + 1, 1
    except Exception:  # noqa: BLE001 - not an image Pillow knows
        return None


def _jpeg_size(f) -> tuple[int, int] | None:
    f.seek(2)
    while True:
        b = f.read(1)
        while b and b != b"\xff":          # garbage between segments
            b = f.read(1)
        while b == b"\xff":                # fill bytes
            b = f.read(1)
        if not b:
            return None
        marker = b[0]
        if marker in (0x01, *range(0xD0, 0xD8)):      # no length
            continue
        if marker in (0xD9, 0xDA):                     # end of image, start of scan: no frame header
            return None
        raw = f.read(2)
        if len(raw) < 2:
            return None
        length = struct.unpack(">H", raw)[0]
        if length < 2:
            return None
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            seg = f.read(5)
            if len(seg) < 5:
                return None
            h, w = struct.unpack(">HH", seg[1:5])
            return w, h
        f.seek(length - 2, 1)
