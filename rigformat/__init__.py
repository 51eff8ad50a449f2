"""The rig description file, ``rig.json``: its data model, reader and writer.

``rig.json`` describes a calibrated rig (written beside every capture, and by ``station rig
calibrate`` as the real rig's calibration): the cameras (intrinsics ``K``, distortion ``dist``,
extrinsics ``R``, ``t`` at turntable angle 0, image size, ring), the turntable, the product plate
and its coded targets, the light channels, and the views of a capture (each camera at each
turntable position, with its composed pose). This module is the one owner of that format: the
simulated rig writes it, the drivers and the station copy a calibration into every capture, the
pipeline reads it. It is pure Python and numpy and imports none of the station's packages, so
every one of them may import it.

Frames and units: millimetres; the rig frame is fixed to the plate (origin at the plate centre,
Z up, plate top at z = 0) and turns with the turntable; cameras follow OpenCV (x right, y down,
z forward, pixel centres at integer coordinates, distortion ``k1, k2, p1, p2, k3``) and
``x_cam = R @ X + t``. A view at turntable angle ``a`` has ``R_view = R @ Rz(a)``, ``t_view = t``.

The document (``FORMAT_VERSION`` 1)::

    version       1 (files without it are version 1)
    units         "mm"
    name          the rig's name (optional)
    cameras       [{id, ring, width, height, K (3x3), dist (5; 4 read as k3 = 0), R (3x3), t (3)}]
    turntable     {axis (3), origin (3), angles_deg [...]}
    plate         {diameter, backdrop (text), colour (3), targets: {type, dictionary,
                   marker_size, markers: [{id, corners (4x3, cv2.aruco order)}]}} (all optional)
    lights        [{channel, name, type, pose (4x4 light-to-rig), max_intensity, color (3)}] (optional)
    views         [{name, camera, turntable_index, turntable_deg, R (3x3), t (3), image}]

Keys this module does not know are kept: `read_rig` holds them in each object's ``extra`` and
`write_rig` writes them back after the known ones, so a file read and written again keeps its
content. `read_rig` checks every field and raises `RigFileError` naming the file, the field and
what was expected.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = [
    "FORMAT_VERSION", "RigFileError", "Pinhole", "Camera", "View", "Light", "Marker", "Targets", "Plate",
    "Turntable", "RigDescription", "project", "read_rig", "write_rig", "parse_rig", "dump_rig",
]

#: The version of the format that `write_rig` writes and the newest that `read_rig` reads.
FORMAT_VERSION = 1


class RigFileError(ValueError):
    """A rig description that does not match the format: ``path`` (the file), ``field`` (where
    in it, e.g. ``cameras[3].K``; empty for the file as a whole), ``problem`` (what is there)
    and ``expected`` (what the format wants there)."""

    def __init__(self, path: str, field: str, problem: str, expected: str, label: str = ""):
        self.path, self.field, self.problem, self.expected = str(path), field, problem, expected
        where = f"{self.path}: {field}" if field else self.path
        if label:
            where += f" ({label})"
        super().__init__(f"{where} {problem}, expected {expected}")


# --------------------------------------------------------------------------- the camera model

def project(X: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) rig-frame points -> ((n, 2) pixel coordinates, (n,) depth in mm) through the
    OpenCV camera ``K``, ``dist`` (k1, k2, p1, p2, k3), ``R``, ``t``. Points behind the camera
    get NaN pixels."""
    Xc = np.asarray(X, dtype=np.float64).reshape(-1, 3) @ R.T + t
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = Xc[:, 0] / z
        y = Xc[:, 1] / z
    k1, k2, p1, p2, k3 = (list(dist) + [0.0] * 5)[:5]
    if k1 or k2 or p1 or p2 or k3:
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x, y = xd, yd
    uv = np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=1)
    uv[z <= 1e-9] = np.nan
    return uv, z


class Pinhole:
    """An OpenCV pinhole camera over the attributes ``K`` (3, 3), ``dist`` (5,), ``R`` (3, 3)
    and ``t`` (3,) of the class that takes it in: a rig's `Camera` (at turntable angle 0), or
    one view of a capture (at that view's angle)."""

    @property
    def centre(self) -> np.ndarray:
        """(3,) camera centre in the rig frame, mm."""
        return -self.R.T @ self.t

    def to_camera(self, X: np.ndarray) -> np.ndarray:
        """(n, 3) rig-frame points -> (n, 3) camera-frame points."""
        return X @ self.R.T + self.t

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) rig-frame points -> ((n, 2) pixel coordinates, (n,) depth in mm); see `project`."""
        return project(X, self.K, self.dist, self.R, self.t)


# --------------------------------------------------------------------------- the records

def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.shape == b.shape
                and bool(np.array_equal(a, b)))
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return a == b


class _Record:
    """Equality field by field, arrays compared exactly (shape and values)."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_same(getattr(self, f.name), getattr(other, f.name)) for f in dataclasses.fields(self))

    __hash__ = None  # type: ignore[assignment]  # holds arrays


def _floats(value: Any) -> np.ndarray:
    return np.asarray(value, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Camera(_Record, Pinhole):
    """One physical camera of the rig, calibrated at turntable angle 0.

    K : (3, 3) float, pixels; dist : (5,) float, k1, k2, p1, p2, k3; R : (3, 3) float,
    rig-to-camera rotation; t : (3,) float, mm.
    """

    id: str
    ring: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("K", "dist", "R", "t"):
            object.__setattr__(self, name, _floats(getattr(self, name)))


@dataclass(frozen=True, eq=False)
class View(_Record):
    """One image of a capture: ``camera`` (an id) at turntable position ``turntable_index``
    (``turntable_deg``), with its composed pose ``R`` (3, 3), ``t`` (3,). ``image`` is the
    image's path relative to the capture folder (``images/<name>.png`` when not given)."""

    name: str
    camera: str
    turntable_index: int | None
    turntable_deg: float
    R: np.ndarray
    t: np.ndarray
    image: str | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("R", "t"):
            object.__setattr__(self, name, _floats(getattr(self, name)))

    @property
    def image_path(self) -> str:
        """The image's path relative to the capture folder."""
        return self.image if self.image is not None else f"images/{self.name}.png"


@dataclass(frozen=True, eq=False)
class Light(_Record):
    """One channel of the lighting controller: ``type`` ``directional`` (shining along its
    pose's local -Z axis) or ``backdrop``; ``pose`` (4, 4) light-to-rig at turntable angle 0;
    ``max_intensity`` the intensity at level 1.0 (the simulated rig's renderer units). The
    fields after ``name`` may be absent (None) for a real rig."""

    channel: int
    name: str
    type: str | None = None
    pose: np.ndarray | None = None
    max_intensity: float | None = None
    color: tuple[float, float, float] | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.pose is not None:
            object.__setattr__(self, "pose", _floats(self.pose))


@dataclass(frozen=True, eq=False)
class Marker(_Record):
    """A printed ArUco marker on the plate: ``corners`` (4, 3) float, rig frame, mm, in
    cv2.aruco order (top-left, top-right, bottom-right, bottom-left of the printed image)."""

    id: int
    corners: np.ndarray
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "corners", _floats(self.corners))


@dataclass(frozen=True, eq=False)
class Targets(_Record):
    """The plate's coded targets: a ``cv2.aruco`` predefined ``dictionary`` of markers of side
    ``marker_size`` mm."""

    type: str | None = "aruco"
    dictionary: str | None = None
    marker_size: float | None = None
    markers: tuple[Marker, ...] = ()
    extra: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Plate(_Record):
    """The product plate: ``diameter`` mm, ``backdrop`` (a description), ``colour`` (linear
    RGB 0..1), ``targets``; each may be absent (None)."""

    diameter: float | None = None
    backdrop: str | None = None
    colour: tuple[float, float, float] | None = None
    targets: Targets | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Turntable(_Record):
    """The turntable: its ``axis`` and ``origin`` in the rig frame and the positions (degrees,
    counter-clockwise seen from above) a capture takes."""

    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angles_deg: tuple[float, ...] = ()
    extra: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class RigDescription(_Record):
    """A whole ``rig.json``: cameras, turntable, plate, lights and a capture's views. ``name``,
    ``plate`` and ``lights`` may be absent (None)."""

    cameras: tuple[Camera, ...]
    views: tuple[View, ...] = ()
    turntable: Turntable = field(default_factory=Turntable)
    plate: Plate | None = None
    lights: tuple[Light, ...] | None = None
    name: str | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)

    def camera(self, camera_id: str) -> Camera:
        for c in self.cameras:
            if c.id == camera_id:
                return c
        raise KeyError(f"no camera {camera_id!r}; cameras are {', '.join(c.id for c in self.cameras)}")


# --------------------------------------------------------------------------- writing

def _list(a: np.ndarray) -> list:
    return np.asarray(a).tolist()


def _with_extra(doc: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    for k, v in extra.items():
        doc.setdefault(k, v)
    return doc


def _camera_doc(c: Camera) -> dict[str, Any]:
    return _with_extra({"id": c.id, "ring": c.ring, "width": c.width, "height": c.height, "K": _list(c.K),
                        "dist": _list(c.dist), "R": _list(c.R), "t": _list(c.t)}, c.extra)


def _view_doc(v: View) -> dict[str, Any]:
    doc: dict[str, Any] = {"name": v.name, "camera": v.camera}
    if v.turntable_index is not None:
        doc["turntable_index"] = v.turntable_index
    doc.update({"turntable_deg": v.turntable_deg, "R": _list(v.R), "t": _list(v.t)})
    if v.image is not None:
        doc["image"] = v.image
    return _with_extra(doc, v.extra)


def _light_doc(li: Light) -> dict[str, Any]:
    doc: dict[str, Any] = {"channel": li.channel, "name": li.name}
    for key, value in (("type", li.type), ("pose", None if li.pose is None else _list(li.pose)),
                       ("max_intensity", li.max_intensity), ("color", None if li.color is None else list(li.color))):
        if value is not None:
            doc[key] = value
    return _with_extra(doc, li.extra)


def _plate_doc(p: Plate) -> dict[str, Any]:
    doc: dict[str, Any] = {}
    if p.diameter is not None:
        doc["diameter"] = p.diameter
    if p.backdrop is not None:
        doc["backdrop"] = p.backdrop
    if p.colour is not None:
        doc["colour"] = list(p.colour)
    if p.targets is not None:
        tg = p.targets
        tdoc: dict[str, Any] = {}
        for key, value in (("type", tg.type), ("dictionary", tg.dictionary), ("marker_size", tg.marker_size)):
            if value is not None:
                tdoc[key] = value
        tdoc["markers"] = [_with_extra({"id": m.id, "corners": _list(m.corners)}, m.extra) for m in tg.markers]
        doc["targets"] = _with_extra(tdoc, tg.extra)
    return _with_extra(doc, p.extra)


def dump_rig(rig: RigDescription) -> dict[str, Any]:
    """The ``rig.json`` document of ``rig`` (plain lists and numbers)."""
    doc: dict[str, Any] = {"version": FORMAT_VERSION, "units": "mm"}
    if rig.name is not None:
        doc["name"] = rig.name
    doc["cameras"] = [_camera_doc(c) for c in rig.cameras]
    tt = rig.turntable
    doc["turntable"] = _with_extra({"axis": list(tt.axis), "origin": list(tt.origin),
                                    "angles_deg": list(tt.angles_deg)}, tt.extra)
    if rig.plate is not None:
        doc["plate"] = _plate_doc(rig.plate)
    if rig.lights is not None:
        doc["lights"] = [_light_doc(li) for li in rig.lights]
    doc["views"] = [_view_doc(v) for v in rig.views]
    return _with_extra(doc, rig.extra)


def write_rig(path: str | Path, rig: RigDescription) -> Path:
    """Write ``rig`` to ``path`` (``rig.json``): JSON indented by one space, written to a
    temporary file beside it and renamed into place, so that the file is whole or absent.
    Returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(dump_rig(rig), indent=1)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "x") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


# --------------------------------------------------------------------------- reading

def _what(value: Any) -> str:
    """How a JSON value reads in an error message."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"the boolean {str(value).lower()}"
    if isinstance(value, str):
        return f"the string {value!r}"
    if isinstance(value, (int, float)):
        return f"the number {value!r}"
    if isinstance(value, Mapping):
        return "an object"
    if isinstance(value, list):
        try:
            shape = np.asarray(value, dtype=np.float64).shape
        except (TypeError, ValueError):
            return f"a list of {len(value)} items"
        if len(shape) == 2:
            return f"a {shape[0]}x{shape[1]} matrix"
        if len(shape) == 1:
            return f"a list of {shape[0]} numbers"
        return f"an array of shape {shape}"
    return type(value).__name__


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


class _Reader:
    """Checks a parsed document field by field; every error names ``path``, the field and what
    was expected there."""

    def __init__(self, path: str):
        self.path = path

    def fail(self, where: str, problem: str, expected: str, label: str = "") -> RigFileError:
        return RigFileError(self.path, where, problem, expected, label)

    def obj(self, value: Any, where: str, label: str = "") -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            raise self.fail(where, f"is {_what(value)}", "an object", label)
        return value

    def get(self, doc: Mapping[str, Any], key: str, where: str, expected: str, label: str = "") -> Any:
        if key not in doc:
            raise self.fail(f"{where}.{key}" if where else key, "is missing", expected, label)
        return doc[key]

    def string(self, value: Any, where: str, label: str = "") -> str:
        if not isinstance(value, str):
            raise self.fail(where, f"is {_what(value)}", "a string", label)
        return value

    def integer(self, value: Any, where: str, minimum: int | None = None, label: str = "") -> int:
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, int) or isinstance(value, bool):
            raise self.fail(where, f"is {_what(value)}", "a whole number", label)
        if minimum is not None and value < minimum:
            raise self.fail(where, f"is {value}", f"a whole number of at least {minimum}", label)
        return value

    def number(self, value: Any, where: str, label: str = "") -> float:
        if not _is_number(value) or not math.isfinite(value):
            raise self.fail(where, f"is {_what(value)}", "a finite number", label)
        return float(value)

    def array(self, value: Any, shape: tuple[int, ...], where: str, expected: str, label: str = "") -> np.ndarray:
        """A nested list of finite numbers of ``shape`` as a float64 array."""
        def walk(v: Any, idx: str) -> None:
            if isinstance(v, list):
                for i, x in enumerate(v):
                    walk(x, f"{idx}[{i}]")
            elif not _is_number(v):
                raise self.fail(where, f"holds {_what(v)}" + (f" at {idx}" if idx else ""), expected, label)
            elif not math.isfinite(v):
                raise self.fail(where, f"holds the non-finite number {v!r} at {idx}", expected, label)

        if not isinstance(value, list):
            raise self.fail(where, f"is {_what(value)}", expected, label)
        walk(value, "")
        try:
            arr = np.asarray(value, dtype=np.float64)
        except ValueError:
            raise self.fail(where, "is a ragged list (rows of different lengths)", expected, label) from None
        if arr.shape != shape:
            raise self.fail(where, f"is {_what(value)}", expected, label)
        return arr

    def triple(self, value: Any, where: str, label: str = "") -> tuple[float, float, float]:
        arr = self.array(value, (3,), where, "a list of 3 numbers", label)
        return (float(arr[0]), float(arr[1]), float(arr[2]))

    @staticmethod
    def extra(doc: Mapping[str, Any], known: Sequence[str]) -> dict[str, Any]:
        return {k: v for k, v in doc.items() if k not in known}

    # ------------------------------------------------------------------ objects
    def camera(self, value: Any, where: str) -> Camera:
        doc = self.obj(value, where)
        cid = self.string(self.get(doc, "id", where, "the camera's id (a string such as 'c00')"), f"{where}.id")
        lab = f"camera {cid}"

        def req(key: str, expected: str) -> Any:
            return self.get(doc, key, where, expected, lab)

        k3 = "5 numbers k1 k2 p1 p2 k3 (or 4, k3 = 0)"
        dist_v = doc.get("dist", [0.0] * 5)
        if isinstance(dist_v, list) and len(dist_v) == 4:
            dist = np.concatenate([self.array(dist_v, (4,), f"{where}.dist", k3, lab), [0.0]])
        else:
            dist = self.array(dist_v, (5,), f"{where}.dist", k3, lab)
        return Camera(
            id=cid,
            ring=self.string(doc.get("ring", ""), f"{where}.ring", lab),
            width=self.integer(req("width", "the image width in pixels"), f"{where}.width", 1, lab),
            height=self.integer(req("height", "the image height in pixels"), f"{where}.height", 1, lab),
            K=self.array(req("K", "the intrinsics, a 3x3 matrix of numbers (pixels)"), (3, 3), f"{where}.K",
                         "a 3x3 matrix of numbers (pixels)", lab),
            dist=dist,
            R=self.array(req("R", "the rotation, a 3x3 matrix of numbers"), (3, 3), f"{where}.R",
                         "a 3x3 rotation matrix of numbers", lab),
            t=self.array(req("t", "the translation, a list of 3 numbers (mm)"), (3,), f"{where}.t",
                         "a list of 3 numbers (mm)", lab),
            extra=self.extra(doc, ("id", "ring", "width", "height", "K", "dist", "R", "t")),
        )

    def view(self, value: Any, where: str) -> View:
        doc = self.obj(value, where)
        name = self.string(self.get(doc, "name", where, "the view's name (a string such as 'c00_t00')"),
                           f"{where}.name")
        lab = f"view {name}"
        ti = doc.get("turntable_index")
        image = doc.get("image")
        return View(
            name=name,
            camera=self.string(self.get(doc, "camera", where, "the id of one of the cameras", lab),
                               f"{where}.camera", lab),
            turntable_index=None if ti is None else self.integer(ti, f"{where}.turntable_index", 0, lab),
            turntable_deg=self.number(doc.get("turntable_deg", 0.0), f"{where}.turntable_deg", lab),
            R=self.array(self.get(doc, "R", where, "the view's rotation, a 3x3 matrix of numbers", lab), (3, 3),
                         f"{where}.R", "a 3x3 rotation matrix of numbers", lab),
            t=self.array(self.get(doc, "t", where, "the view's translation, a list of 3 numbers (mm)", lab), (3,),
                         f"{where}.t", "a list of 3 numbers (mm)", lab),
            image=None if image is None else self.string(image, f"{where}.image", lab),
            extra=self.extra(doc, ("name", "camera", "turntable_index", "turntable_deg", "R", "t", "image")),
        )

    def light(self, value: Any, where: str) -> Light:
        doc = self.obj(value, where)
        channel = self.integer(self.get(doc, "channel", where, "the light's channel (a whole number)"),
                               f"{where}.channel", 0)
        lab = f"light channel {channel}"
        opt = {k: doc.get(k) for k in ("type", "pose", "max_intensity", "color")}
        return Light(
            channel=channel,
            name=self.string(doc.get("name", f"ch{channel}"), f"{where}.name", lab),
            type=None if opt["type"] is None else self.string(opt["type"], f"{where}.type", lab),
            pose=None if opt["pose"] is None else self.array(opt["pose"], (4, 4), f"{where}.pose",
                                                              "a 4x4 matrix of numbers (light to rig)", lab),
            max_intensity=(None if opt["max_intensity"] is None
                           else self.number(opt["max_intensity"], f"{where}.max_intensity", lab)),
            color=None if opt["color"] is None else self.triple(opt["color"], f"{where}.color", lab),
            extra=self.extra(doc, ("channel", "name", "type", "pose", "max_intensity", "color")),
        )

    def targets(self, value: Any) -> Targets:
        tdoc = self.obj(value, "plate.targets")
        markers_v = tdoc.get("markers", [])
        if not isinstance(markers_v, list):
            raise self.fail("plate.targets.markers", f"is {_what(markers_v)}", "a list of markers")
        markers = []
        for i, m in enumerate(markers_v):
            w = f"plate.targets.markers[{i}]"
            mdoc = self.obj(m, w)
            mid = self.integer(self.get(mdoc, "id", w, "the marker's id (a whole number)"), f"{w}.id", 0)
            lab = f"marker {mid}"
            corners = self.array(self.get(mdoc, "corners", w, "its 4 corners, a 4x3 matrix (mm)", lab), (4, 3),
                                 f"{w}.corners", "a 4x3 matrix of numbers (mm)", lab)
            markers.append(Marker(mid, corners, self.extra(mdoc, ("id", "corners"))))
        ids = [m.id for m in markers]
        if len(set(ids)) != len(ids):
            raise self.fail("plate.targets.markers", f"list marker ids {ids} with repeats", "unique marker ids")
        ms, kind, dic = tdoc.get("marker_size"), tdoc.get("type"), tdoc.get("dictionary")
        return Targets(
            type=None if kind is None else self.string(kind, "plate.targets.type"),
            dictionary=None if dic is None else self.string(dic, "plate.targets.dictionary"),
            marker_size=None if ms is None else self.number(ms, "plate.targets.marker_size"),
            markers=tuple(markers),
            extra=self.extra(tdoc, ("type", "dictionary", "marker_size", "markers")),
        )

    def plate(self, value: Any) -> Plate:
        doc = self.obj(value, "plate")
        diameter, backdrop, colour = doc.get("diameter"), doc.get("backdrop"), doc.get("colour")
        return Plate(
            diameter=None if diameter is None else self.number(diameter, "plate.diameter"),
            backdrop=None if backdrop is None else self.string(backdrop, "plate.backdrop"),
            colour=None if colour is None else self.triple(colour, "plate.colour"),
            targets=None if doc.get("targets") is None else self.targets(doc["targets"]),
            extra=self.extra(doc, ("diameter", "backdrop", "colour", "targets")),
        )

    def turntable(self, value: Any) -> Turntable:
        doc = self.obj(value, "turntable")
        angles = doc.get("angles_deg", [])
        if not isinstance(angles, list):
            raise self.fail("turntable.angles_deg", f"is {_what(angles)}", "a list of angles in degrees")
        return Turntable(
            axis=self.triple(doc.get("axis", [0.0, 0.0, 1.0]), "turntable.axis"),
            origin=self.triple(doc.get("origin", [0.0, 0.0, 0.0]), "turntable.origin"),
            angles_deg=tuple(self.number(a, f"turntable.angles_deg[{i}]") for i, a in enumerate(angles)),
            extra=self.extra(doc, ("axis", "origin", "angles_deg")),
        )

    def rig(self, value: Any) -> RigDescription:
        if not isinstance(value, Mapping):
            raise self.fail("", f"holds {_what(value)}", "a JSON object (the rig description)")
        doc = value
        version = self.integer(doc.get("version", 1), "version", 1)
        if version > FORMAT_VERSION:
            raise self.fail("version", f"is {version}, a newer format than this station reads",
                            f"version {FORMAT_VERSION} or older")
        units = doc.get("units", "mm")
        if units != "mm":
            raise self.fail("units", f"is {_what(units)}", "'mm' (millimetres)")
        cams_v = self.get(doc, "cameras", "", "a list of cameras")
        if not isinstance(cams_v, list) or not cams_v:
            raise self.fail("cameras", "is an empty list" if cams_v == [] else f"is {_what(cams_v)}",
                            "a list of at least one camera")
        cameras = tuple(self.camera(c, f"cameras[{i}]") for i, c in enumerate(cams_v))
        ids = [c.id for c in cameras]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise self.fail("cameras", f"list the camera id(s) {', '.join(dup)} more than once", "unique camera ids")
        views_v = doc.get("views", [])
        if not isinstance(views_v, list):
            raise self.fail("views", f"is {_what(views_v)}", "a list of views")
        views = tuple(self.view(v, f"views[{i}]") for i, v in enumerate(views_v))
        known = set(ids)
        for i, v in enumerate(views):
            if v.camera not in known:
                raise self.fail(f"views[{i}].camera", f"names camera {v.camera!r}",
                                f"one of the cameras ({', '.join(ids)})", f"view {v.name}")
        names = [v.name for v in views]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise self.fail("views", f"list the view name(s) {', '.join(dup[:5])} more than once", "unique view names")
        lights = None
        if doc.get("lights") is not None:
            lights_v = doc["lights"]
            if not isinstance(lights_v, list):
                raise self.fail("lights", f"is {_what(lights_v)}", "a list of lights")
            lights = tuple(self.light(li, f"lights[{i}]") for i, li in enumerate(lights_v))
            chans = [li.channel for li in lights]
            if len(set(chans)) != len(chans):
                raise self.fail("lights", f"list channels {chans} with repeats", "one light per channel")
        name = doc.get("name")
        return RigDescription(
            cameras=cameras,
            views=views,
            turntable=Turntable() if doc.get("turntable") is None else self.turntable(doc["turntable"]),
            plate=None if doc.get("plate") is None else self.plate(doc["plate"]),
            lights=lights,
            name=None if name is None else self.string(name, "name"),
            extra=self.extra(doc, ("version", "units", "name", "cameras", "turntable", "plate", "lights", "views")),
        )


def parse_rig(doc: Any, source: str | Path = "rig.json") -> RigDescription:
    """The `RigDescription` of a ``rig.json`` document already parsed from JSON; `RigFileError`
    names ``source`` when it does not match the format."""
    return _Reader(str(source)).rig(doc)


def read_rig(path: str | Path) -> RigDescription:
    """Read and check the ``rig.json`` at ``path``. Raises `RigFileError` naming the file, the
    field and what was expected (a missing or unreadable file, not JSON, a missing camera
    field, a matrix of the wrong shape, a string where a number belongs, ...)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise RigFileError(str(path), "", "is missing", "the rig description (rig.json)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RigFileError(str(path), "", f"cannot be read ({exc})", "a readable text file") from None
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise RigFileError(str(path), "", f"is not readable JSON: {exc}", "a JSON document") from None
    return parse_rig(doc, path)
