"""The reconstruct stage: capture folder -> product masks and a watertight mesh in the rig frame.

    from pipeline.reconstruct import ReconstructConfig, reconstruct
    result = reconstruct(Path("capture"), Path("job"))   # writes job/reconstruct/

Outputs under ``job/reconstruct/``:
  ``masks/<view>.png``  0/255 product masks, one per view;
  ``mesh.ply``          the visual hull, rig frame, mm, watertight, normals outward;
  ``stage.json``        inputs, config, timings, warnings, and results (calibration check,
                        mesh statistics).

Calibrated mode carves the visual hull of the silhouettes as a signed distance field (see
`pipeline.reconstruct.hull`). Known limits of a visual hull: it cannot see recesses (a can's
sunken lid, a bottle's concave base) and it is slightly too big where no view lies in the
plane of a flat face (a shallow tent over the faces of a box between camera directions)
and over flat tops (a roof whose height is the top's radius times the slope of the
lowest line of sight). The roof over a flat top is cut where a plane sweep finds the top
in the images (`pipeline.reconstruct.planes`); the tent over a box's side faces stays.

SfM mode (``mode="sfm"``, and automatically when the calibration check flags more than half
of the cameras as moved, ``auto_sfm``) recovers the cameras from the images and the plate's
coded targets (`pipeline.reconstruct.sfm`), then segments and carves with them; its report
is ``results["sfm"]``.

Modules:
  `pipeline.reconstruct.stage`        the stage (`reconstruct`, `read_images`);
  `pipeline.reconstruct.config`       its settings (`ReconstructConfig`);
  `pipeline.reconstruct.carving`      the visual hull of the masks: carved, roof cut, meshed;
  `pipeline.reconstruct.capture`, `calibration`: the capture folder and the calibration check;
  `pipeline.reconstruct.segment`      the masks (`segment_capture`), with `clean_plate`,
                                      `matting` and `limb` (differencing against the empty rig)
                                      and `background_model` (no empty-rig images), `masks`;
  `pipeline.reconstruct.hull`, `planes`: the silhouettes' distance field and the flat top;
  `pipeline.reconstruct.sfm`          the cameras by structure from motion, with `sfm_colmap`
                                      (pycolmap's steps), `sfm_targets` (the metric frame from
                                      the plate targets) and `sfm_poses` (the turntable).
"""
from __future__ import annotations

from pipeline.reconstruct.calibration import check_calibration
from pipeline.reconstruct.capture import Capture, View, load_capture
from pipeline.reconstruct.carving import carve_hull, clip_roof, mesh_hull, reconstruct_from_masks
from pipeline.reconstruct.config import MODES, ReconstructConfig
from pipeline.reconstruct.hull import FieldGrid, SilhouetteField, carve_field, mesh_field
from pipeline.reconstruct.planes import clip_above, clip_loss_mm, find_top_plane, silhouette_top
from pipeline.reconstruct.segment import SegmentConfig, segment_capture, uses_clean_plate
from pipeline.reconstruct.sfm import SfmConfig, recover_views
from pipeline.reconstruct.stage import STAGE, read_images, reconstruct

__all__ = [
    "ReconstructConfig", "reconstruct", "reconstruct_from_masks", "carve_hull", "clip_roof", "mesh_hull", "load_capture", "Capture", "View",
    "SegmentConfig", "segment_capture", "check_calibration", "read_images", "STAGE", "MODES", "uses_clean_plate",
    "FieldGrid", "SilhouetteField", "carve_field", "mesh_field", "clip_above", "clip_loss_mm", "find_top_plane",
    "silhouette_top", "SfmConfig", "recover_views",
]

