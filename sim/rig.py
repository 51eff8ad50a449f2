"""Rig geometry as data: cameras, turntable, product plate with coded targets, lights.

Frames and units follow docs/architecture.md (Units and frames): millimetres; the rig frame is fixed to the product plate
(origin at the plate centre, Z up, plate top at z = 0) and turns with the turntable; cameras use
the OpenCV convention (x right, y down, z forward) and ``x_cam = R @ X + t`` maps rig-frame points
at turntable angle 0 to camera coordinates. At turntable angle ``a`` (counter-clockwise seen from
above) a view's pose is ``R_view = R @ Rz(a)``, ``t_view = t``.

Presets (:func:`rig_preset`):

* ``default``: 1280x960, three rings of 8 cameras (low 5 deg, mid 30 deg, high 60 deg elevation,
  azimuths staggered between rings) plus one top-down camera, turntable at 0, 15 and 30 deg:
  25 cameras, 75 views.
* ``ci``: the same geometry at 640x480 with one turntable position (25 views), for fast tests.

The camera, light and marker records and the ``rig.json`` file are `rigformat`'s (`Camera`,
`Light`, `Marker` are re-exported here); `Rig.description` gives the rig as that file describes it.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

import rigformat
from rigformat import Camera, Light, Marker
from sim.errors import RigError

#: ArUco dictionary of the plate targets (a ``cv2.aruco`` predefined dictionary name).
ARUCO_DICTIONARY = "DICT_4X4_50"
#: Cells across one printed marker including its one-cell black border (4x4 bits + 2).
ARUCO_CELLS = 6


#: Colour of the rig's lights (linear RGB).
WHITE = (1.0, 1.0, 1.0)

#: Random placement on the plate: offset radius up to this, mm.
MAX_OFFSET_MM = 15.0


def random_placement(rng: np.random.Generator) -> tuple[float, float, float]:
    """(yaw deg, dx mm, dy mm) as an operator would place a product: any yaw, near the centre."""
    yaw = float(rng.uniform(0.0, 360.0))
    r = MAX_OFFSET_MM * math.sqrt(float(rng.uniform()))
    a = float(rng.uniform(0.0, 2 * math.pi))
    return yaw, r * math.cos(a), r * math.sin(a)


def rotz(deg: float) -> np.ndarray:
    """(3, 3) rotation about +Z by ``deg`` degrees, counter-clockwise seen from above."""
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def look_at(centre: Sequence[float], target: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera ``(R, t)`` (OpenCV convention) of a camera at ``centre`` looking at
    ``target``, image rows pointing down the world Z axis (no roll). Straight-down cameras get
    image x along rig +X and image y along rig -Y."""
    c = np.asarray(centre, float)
    z = np.asarray(target, float) - c
    z /= np.linalg.norm(z)
    down = np.array([0.0, 0.0, -1.0])
    x = np.cross(down, z)
    if np.linalg.norm(x) < 1e-9:  # looking straight up or down
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ c


@dataclass(frozen=True)
class Plate:
    """The product plate: a disc on the turntable with ArUco markers printed around its rim
    (each on a white quiet zone one cell wide), inside a uniform cyclorama backdrop."""

    diameter: float = 440.0
    colour: tuple[float, float, float] = (0.42, 0.42, 0.44)
    backdrop_colour: tuple[float, float, float] = (0.80, 0.80, 0.80)
    dictionary: str = ARUCO_DICTIONARY
    marker_size: float = 30.0
    markers: tuple[Marker, ...] = ()

    def description(self) -> rigformat.Plate:
        """The plate as ``rig.json`` describes it."""
        rgb = [int(round(255 * c)) for c in self.backdrop_colour]
        return rigformat.Plate(
            diameter=self.diameter,
            backdrop=f"uniform light-grey cyclorama, sRGB {rgb[0]},{rgb[1]},{rgb[2]} at full backdrop light",
            colour=self.colour,
            targets=rigformat.Targets("aruco", self.dictionary, self.marker_size, self.markers),
        )


def ring_markers(n: int = 16, radius: float = 190.0, size: float = 30.0, first_id: int = 0) -> tuple[Marker, ...]:
    """``n`` markers of side ``size`` mm centred on a circle of ``radius`` mm, each printed with
    its top edge facing outward, ids ``first_id ...``."""
    out = []
    h = size / 2.0
    for i in range(n):
        phi = 2 * math.pi * i / n
        c = np.array([radius * math.cos(phi), radius * math.sin(phi)])
        up = np.array([math.cos(phi), math.sin(phi)])
        right = np.array([up[1], -up[0]])
        pts = [c + h * up - h * right, c + h * up + h * right, c - h * up + h * right, c - h * up - h * right]
        out.append(Marker(first_id + i, np.array([[p[0], p[1], 0.0] for p in pts])))
    return tuple(out)


@dataclass(frozen=True)
class View:
    """One image of a capture: a camera at one turntable position, with its composed pose."""

    name: str
    camera: str
    camera_index: int
    turntable_index: int
    turntable_deg: float
    R: np.ndarray
    t: np.ndarray

    @property
    def image(self) -> str:
        return f"images/{self.name}.png"

    def description(self) -> rigformat.View:
        """The view as ``rig.json`` lists it."""
        return rigformat.View(self.name, self.camera, self.turntable_index, self.turntable_deg, self.R, self.t,
                              self.image)


def view_name(camera_index: int, turntable_index: int) -> str:
    """``c<CC>_t<PP>``: the capture folder's view name."""
    return f"c{camera_index:02d}_t{turntable_index:02d}"


@dataclass(frozen=True)
class Rig:
    """A whole rig: cameras, turntable positions, plate and lights (see module docstring)."""

    name: str
    cameras: tuple[Camera, ...]
    turntable_deg: tuple[float, ...]
    plate: Plate
    lights: tuple[Light, ...]
    turntable_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    turntable_origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        ids = [c.id for c in self.cameras]
        if len(set(ids)) != len(ids):
            raise RigError(f"rig '{self.name}': camera ids must be unique, got {ids}")
        if not self.turntable_deg:
            raise RigError(f"rig '{self.name}': needs at least one turntable position")
        chans = [light.channel for light in self.lights]
        if chans != list(range(len(chans))):
            raise RigError(f"rig '{self.name}': light channels must be 0..{len(chans) - 1} in order, got {chans}")

    def camera_index(self, camera_id: str) -> int:
        for i, c in enumerate(self.cameras):
            if c.id == camera_id:
                return i
        raise RigError(f"rig '{self.name}' has no camera '{camera_id}'; cameras are "
                       f"{self.cameras[0].id}..{self.cameras[-1].id}")

    def camera(self, camera_id: str) -> Camera:
        return self.cameras[self.camera_index(camera_id)]

    @staticmethod
    def view_pose(camera: Camera, turntable_deg: float) -> tuple[np.ndarray, np.ndarray]:
        """World-to-camera ``(R, t)`` of ``camera`` with the plate turned by ``turntable_deg``."""
        return camera.R @ rotz(turntable_deg), camera.t.copy()

    def views(self, skip_cameras: Iterable[str] = ()) -> list[View]:
        """Every view of a capture (each camera at each turntable position), camera-major
        within each turntable position, leaving out the cameras in ``skip_cameras``."""
        skip = set(skip_cameras)
        unknown = skip - {c.id for c in self.cameras}
        if unknown:
            raise RigError(f"rig '{self.name}' has no camera(s) {sorted(unknown)}")
        out = []
        for p, deg in enumerate(self.turntable_deg):
            for i, cam in enumerate(self.cameras):
                if cam.id in skip:
                    continue
                R, t = self.view_pose(cam, deg)
                out.append(View(view_name(i, p), cam.id, i, p, float(deg), R, t))
        return out

    def default_light_levels(self) -> list[float]:
        """Every channel fully on."""
        return [1.0] * len(self.lights)

    def description(self, views: Sequence[View] | None = None) -> rigformat.RigDescription:
        """The rig as ``rig.json`` describes it (`rigformat`), with ``views`` (default: all)."""
        views = self.views() if views is None else views
        return rigformat.RigDescription(
            cameras=self.cameras,
            views=tuple(v.description() for v in views),
            turntable=rigformat.Turntable(tuple(self.turntable_axis), tuple(self.turntable_origin),
                                          tuple(float(a) for a in self.turntable_deg)),
            plate=self.plate.description(),
            lights=self.lights,
            name=self.name,
        )

    def to_json(self, views: Sequence[View] | None = None) -> dict:
        """The ``rig.json`` document (capture folder contract) for ``views`` (default: all)."""
        return rigformat.dump_rig(self.description(views))

    def with_turntable(self, angles_deg: Sequence[float]) -> "Rig":
        return dataclasses.replace(self, turntable_deg=tuple(float(a) for a in angles_deg))


def _rotation_to_qvec(R: np.ndarray) -> np.ndarray:
    """COLMAP quaternion (qw, qx, qy, qz), qw >= 0, of the rotation matrix ``R``."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return -q if q[0] < 0 else q


def write_rig_json(path: Path, rig: Rig, views: Sequence[View] | None = None) -> Path:
    """Write the ``rig.json`` of ``rig`` with ``views`` (default: all) to ``path`` (`rigformat.write_rig`)."""
    return rigformat.write_rig(path, rig.description(views))


def write_colmap(folder: Path, rig: Rig, views: Sequence[View] | None = None) -> Path:
    """COLMAP text model of ``views``: ``cameras.txt`` (one OPENCV camera per physical camera,
    ids 1..N in rig order), ``images.txt`` (world-to-camera qvec/tvec, image names relative to
    ``images/``), and an empty ``points3D.txt``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    views = rig.views() if views is None else views
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(rig.cameras)}"]
    for i, c in enumerate(rig.cameras):
        fx, fy, cx, cy = c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]
        k1, k2, p1, p2 = c.dist[:4]
        params = " ".join(f"{v:.10g}" for v in (fx, fy, cx, cy, k1, k2, p1, p2))
        lines.append(f"{i + 1} OPENCV {c.width} {c.height} {params}")
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(views)}, mean observations per image: 0"]
    for j, v in enumerate(views):
        q = _rotation_to_qvec(v.R)
        vals = " ".join(f"{x:.12g}" for x in (*q, *v.t))
        lines.append(f"{j + 1} {vals} {v.camera_index + 1} {v.name}.png")
        lines.append("")
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    (folder / "points3D.txt").write_text("# 3D point list with one line of data per point:\n"
                                         "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
                                         "# Number of points: 0, mean track length: 0\n")
    return folder


def default_lights() -> tuple[Light, ...]:
    """Four softboxes (key, fill, top, rim) and the backdrop lamps."""

    def directional(azimuth: float, elevation: float) -> np.ndarray:
        # pose whose -Z axis points from the light toward the plate centre
        a, e = math.radians(azimuth), math.radians(elevation)
        towards_light = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        pose = np.eye(4)
        R, _ = look_at(towards_light * 1000.0, (0.0, 0.0, 0.0))  # OpenCV: +z toward target
        cam_to_rig = R.T @ np.diag([1.0, -1.0, -1.0])  # OpenGL: -z toward target
        pose[:3, :3] = cam_to_rig
        pose[:3, 3] = towards_light * 1500.0
        return pose

    return (
        Light(0, "key", "directional", directional(-60.0, 40.0), 2.0, WHITE),
        Light(1, "fill", "directional", directional(120.0, 25.0), 1.2, WHITE),
        Light(2, "top", "directional", directional(0.0, 90.0), 0.8, WHITE),
        Light(3, "rim", "directional", directional(30.0, 15.0), 0.8, WHITE),
        Light(4, "backdrop", "backdrop", np.eye(4), 1.0, WHITE),
    )


# Ring layout of the presets: (name, elevation deg, azimuth offset deg, aim height mm), chosen
# so that every view holds the whole plate and a product of up to 360 mm height and 180 mm
# across (320 x 120 mm boxes included).
RINGS = (("low", 5.0, 0.0, 130.0), ("mid", 30.0, 22.5, 110.0), ("high", 60.0, 11.25, 100.0))


def build_rig(
    name: str = "default",
    width: int = 1280,
    height: int = 960,
    turntable_deg: Sequence[float] = (0.0, 15.0, 30.0),
    rings: Sequence[tuple[str, float, float, float]] = RINGS,
    per_ring: int = 8,
    top: bool = True,
    distance: float = 700.0,
    top_height: float = 810.0,
    focal_ratio: float = 0.9,
    distortion: Sequence[float] = (0.0, 0.0, 0.0, 0.0, 0.0),
    calibration_seed: int = 20240601,
) -> Rig:
    """A ring rig: ``rings`` (name, elevation deg, azimuth offset deg, aim height mm) of
    ``per_ring`` cameras at ``distance`` mm from their aim point on the Z axis, plus a top-down
    camera ``top_height`` mm above the plate. Intrinsics are those of a calibrated
    camera: focal length ``focal_ratio * width`` pixels, varying by up to 0.4 % and the
    principal point by up to 3 px between cameras (fixed by ``calibration_seed``)."""
    if width < 32 or height < 32:
        raise RigError(f"rig '{name}': resolution must be at least 32x32, got {width}x{height}")
    if per_ring < 1:
        raise RigError(f"rig '{name}': per_ring must be >= 1, got {per_ring}")
    dist = np.asarray(distortion, float)
    if dist.shape != (5,):
        raise RigError(f"rig '{name}': distortion must be 5 numbers k1 k2 p1 p2 k3, got {list(distortion)}")
    rng = np.random.default_rng(calibration_seed)
    cams: list[Camera] = []

    def intrinsics() -> np.ndarray:
        f = focal_ratio * width * (1.0 + rng.uniform(-0.004, 0.004))
        cx = (width - 1) / 2.0 + rng.uniform(-3, 3) * width / 1280.0
        cy = (height - 1) / 2.0 + rng.uniform(-3, 3) * width / 1280.0
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

    for ring, elev, offset, aim_height in rings:
        aim = np.array([0.0, 0.0, aim_height])
        for k in range(per_ring):
            az = math.radians(offset + 360.0 * k / per_ring)
            e = math.radians(elev)
            centre = aim + distance * np.array([math.cos(e) * math.cos(az), math.cos(e) * math.sin(az), math.sin(e)])
            R, t = look_at(centre, aim)
            cams.append(Camera(f"c{len(cams):02d}", ring, width, height, intrinsics(), dist.copy(), R, t))
    if top:
        centre = np.array([0.0, 0.0, top_height])
        R, t = look_at(centre, (0.0, 0.0, 0.0))
        cams.append(Camera(f"c{len(cams):02d}", "top", width, height, intrinsics(), dist.copy(), R, t))
    return Rig(name, tuple(cams), tuple(float(a) for a in turntable_deg), Plate(markers=ring_markers()),
               default_lights())


PRESETS = ("default", "ci")


def rig_preset(name: str = "default", width: int | None = None, height: int | None = None,
               turntable_deg: Sequence[float] | None = None) -> Rig:
    """A named rig (``default`` or ``ci``, see module docstring), optionally at another
    resolution or other turntable positions."""
    if name == "default":
        w, h, tt = 1280, 960, (0.0, 15.0, 30.0)
    elif name == "ci":
        w, h, tt = 640, 480, (0.0,)
    else:
        raise RigError(f"unknown rig preset '{name}'; expected one of {', '.join(PRESETS)}")
    return build_rig(name, width or w, height or h, tuple(tt if turntable_deg is None else turntable_deg))


def project(points: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(n, 2) pixel coordinates of (n, 3) rig-frame points through an OpenCV camera
    (`rigformat.project`, the pipeline's projection)."""
    uv, _ = rigformat.project(points, np.asarray(K, float), np.asarray(dist, float), np.asarray(R, float),
                              np.asarray(t, float))
    return uv
