"""The reconstruct stage's settings (`ReconstructConfig`, ``[pipeline.reconstruct]``)."""
from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.reconstruct.segment import SegmentConfig
from pipeline.reconstruct.sfm import SfmConfig
from pipeline.stage import StageConfig, option

MODES = ("calibrated", "sfm")


@dataclass
class ReconstructConfig(StageConfig):
    """Settings of the reconstruct stage."""

    mode: str = option("calibrated", "calibrated: carve with the rig calibration; sfm: recover the cameras by structure from motion.", choices=MODES)
    voxel_mm: float = option(1.0, "Finest grid step of the distance-field carving, mm (marching cubes on the distance field places the surface to a fraction of it: 0.5 mm gains under 0.02 mm on the simulated rig at four times the cost).", min=0.05, max=10.0)
    coarse_mm: float = option(8.0, "Grid step of the first carving pass over the whole plate, mm.", min=0.5, max=50.0)
    max_height_mm: float = option(450.0, "Tallest product the carving looks for, mm above the plate.", min=10.0, max=2000.0)
    tolerated_misses: int = option(-1, "Views a point may fall outside of and still be carved in (0: the exact visual hull; 1-2 tolerate silhouettes that lost part of the product, at the cost of concavities only one view sees; -1: 0 with clean-plate masks, 1 with modelled backgrounds).", min=-1, max=5)
    keep_largest: bool = option(True, "Keep only the largest connected piece of the hull (a product is one piece).")
    clip_top: bool = option(True, "Cut the hull's roof over a flat top at the plane where the views' images agree (plane sweep, `pipeline.reconstruct.planes`).")
    clip_silhouettes: bool = option(False, "Where the images show no top plane, cut the hull's roof at the lowest height no low view's silhouette notices (`pipeline.reconstruct.planes.silhouette_top`: a flat top within about a voxel; but where every camera looks down on the top, a dome's cap is as hidden as a roof and loses its top few mm, so it is off unless the products have flat tops).")
    clip_max_loss_mm: float = option(0.5, "A top plane is cut only where no low view's silhouette would lose more than this (99th percentile, mm): a roof is hidden behind the product in every view, a can's rim or a cone's tip is not.", min=0.0, max=10.0)
    check_calibration: bool = option(True, "Re-project the plate targets and flag cameras that moved.")
    calibration_tolerance_px: float = option(3.0, "Median target re-projection error above which a camera counts as moved, px.", min=0.1, max=100.0)
    exclude_moved_cameras: bool = option(True, "Leave out of the carving the views of cameras the calibration check flags as moved.")
    segment: SegmentConfig = field(default_factory=SegmentConfig, metadata={"help": "Segmentation settings."})
    auto_sfm: bool = option(True, "Switch to mode sfm when the calibration check flags more than half of the cameras as moved.")
    sfm: SfmConfig = field(default_factory=SfmConfig, metadata={"help": "Structure-from-motion settings (mode sfm)."})

    def validate(self) -> None:
        super().validate()
        self.segment.validate()
        self.sfm.validate()
