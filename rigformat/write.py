"""Writing ``rig.json``: a `RigDescription` as its document (`dump_rig`) and as a file
written whole or not at all (`write_rig`); unknown keys kept in ``extra`` go back after the known
ones."""
from __future__ import annotations

import json
import os
import uuid
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from rigformat.records import FORMAT_VERSION, Camera, Light, Plate, RigDescription, View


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
