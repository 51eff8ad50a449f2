"""The records of a rig description: cameras, views, lights, the plate and its targets, the
turntable and the whole rig; frozen, compared field by field (arrays exactly)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from rigformat.camera import Pinhole

#: The version of the format that `write_rig` writes and the newest that `read_rig` reads.
FORMAT_VERSION = 1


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
