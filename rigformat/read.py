"""Reading ``rig.json``: every field checked, every error a `RigFileError` naming the file, the
field and what was expected there; unknown keys kept in each record's ``extra``."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from rigformat.errors import RigFileError
from rigformat.records import (
    FORMAT_VERSION, Camera, Light, Marker, Plate, RigDescription, Targets, Turntable, View,
)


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
