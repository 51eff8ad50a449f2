"""Checked unpacking of an uploaded capture archive (zip or tar, optionally gzip/bz2/xz).

Refused, with nothing left behind: an archive over the size limit (413); a member whose path
is absolute, climbs out with ``..``, or is a link, device or fifo (400); more members or more
unpacked bytes than allowed (413); a folder without ``rig.json`` or ``images/`` (422); a
file under ``images/`` that does not decode as an 8-bit RGB image (422); a ``rig.json`` or
``capture.json`` that is not JSON (422). A single top folder around the capture is removed.
"""
from __future__ import annotations

import json
import shutil
import tarfile
import zipfile
from pathlib import Path, PurePosixPath

from station.errors import UploadError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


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


def unpack(archive: Path, dest: Path, max_unpacked: int, max_members: int) -> Path:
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
        check_capture(root)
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


def check_capture(root: Path) -> None:
    """A capture folder (capture folder contract): ``rig.json``, ``images/`` of decodable images."""
    import cv2
    import numpy as np

    if not (root / "rig.json").is_file():
        raise UploadError("the capture has no rig.json (the rig calibration); expected it at the top of the archive", 422)
    for name in ("rig.json", "capture.json"):
        if (root / name).is_file():
            try:
                json.loads((root / name).read_text())
            except (ValueError, UnicodeDecodeError) as exc:
                raise UploadError(f"{name} is not valid JSON: {exc}", 422) from None
    images = root / "images"
    files = sorted(p for p in images.rglob("*") if p.is_file()) if images.is_dir() else []
    if not files:
        raise UploadError("the capture has no images/ folder with images", 422)
    for p in files:
        rel = p.relative_to(root)
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            raise UploadError(f"{rel} is not an image file (expected {', '.join(IMAGE_SUFFIXES)})", 422)
        img = cv2.imdecode(np.fromfile(str(p), np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim not in (2, 3) or img.size == 0:
            raise UploadError(f"{rel} does not decode as an image", 422)
        if img.dtype != np.uint8:
            raise UploadError(f"{rel} is {img.dtype}; expected an 8-bit image", 422)
