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

from rigformat.camera import Pinhole, project
from rigformat.errors import RigFileError
from rigformat.read import parse_rig, read_rig
from rigformat.records import (
    FORMAT_VERSION, Camera, Light, Marker, Plate, RigDescription, Targets, Turntable, View,
)
from rigformat.write import dump_rig, write_rig

__all__ = [
    "FORMAT_VERSION", "RigFileError", "Pinhole", "Camera", "View", "Light", "Marker", "Targets", "Plate",
    "Turntable", "RigDescription", "project", "read_rig", "write_rig", "parse_rig", "dump_rig",
]
