"""Separating the product from the backdrop and the plate in every view (`segment_capture`).

Clean plate (default when the capture has ``background/``; `pipeline.reconstruct.clean_plate`).
Every image is differenced against its own view of the empty rig, taken when the rig was
calibrated: exposure matched per channel, colour difference against the sensor noise at half
resolution, kept by hysteresis; the boundary is then placed at full resolution where a pixel
is half product, half background (`pipeline.reconstruct.matting`), corrected for a rounded
product's dark limb (`pipeline.reconstruct.limb`). Cameras that moved since calibration get
their empty-rig image registered to the view first (plate targets' homography).
On the simulated default rig: median IoU 0.99-0.996 against the truth masks, masks unbiased
to about 0.1 px; about 20 ms per 1280x960 view. Known limit: a face with the plate's own
colour and shading is invisible where it stands over the plate; the hull then loses it in
those views.

Background model (captures without ``background/``; `pipeline.reconstruct.background_model`).
A view's plate is modelled by the median of the other views at the same turntable position
warped onto it through the plate's homographies, the backdrop by its colour statistics at
the image border; the colour difference to that model is thresholded, and by default only
what the views agree on (a coarse hull carved from generous masks) is kept. Known weakness:
product regions within a few Lab units of the plate or backdrop behind them are lost (masks
of high precision, a recall of 0.8-0.95 on the simulated rig).

The masks' own helpers (holes, specks, `BoundaryCoverage`) are in `pipeline.reconstruct.masks`;
the functions of those modules are importable from here too.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from pipeline.errors import SegmentationError
from pipeline.reconstruct.background_model import (background_difference, boundary_matting, plate_homography, plate_mask,
                                                   refine, segment_modelled_background)
from pipeline.reconstruct.capture import Capture, View
from pipeline.reconstruct.clean_plate import clean_plate_mask, clean_plate_matte, register_background
from pipeline.reconstruct.limb import limb_growth, limb_shares
from pipeline.reconstruct.masks import BoundaryCoverage, fill_holes
from pipeline.reconstruct.matting import boundary_coverage, edge_matting
from pipeline.stage import StageConfig, option

__all__ = [
    "SegmentConfig", "segment_capture", "segment_clean_plate", "uses_clean_plate", "BoundaryCoverage", "fill_holes",
    "clean_plate_mask", "clean_plate_matte", "register_background", "edge_matting", "boundary_coverage", "limb_shares",
    "limb_growth", "plate_homography", "plate_mask", "background_difference", "refine", "boundary_matting",
    "segment_modelled_background",
]


@dataclass
class SegmentConfig(StageConfig):
    """Settings of the segmentation."""

    background: str = option("auto", "auto: difference every image against its view of the empty rig when the capture has background/ (clean plate), else model the background from the other views; clean_plate: require background/; model: always model it.", choices=("auto", "clean_plate", "model"))
    noise_factor: float = option(7.0, "Clean plate: a pixel is product candidate where its smoothed colour difference exceeds the background's typical difference by this many robust standard deviations.", min=2.0, max=50.0)
    strong_factor: float = option(3.0, "Clean plate: candidate regions must hold pixels this many times above the candidate threshold.", min=1.0, max=20.0)
    coverage: bool = option(True, "Clean plate: also measure the product's share of every boundary pixel (the matte), so that the carving places each silhouette's boundary within its pixels instead of on a pixel staircase.")
    limb_fit: bool = option(True, "Clean plate, with coverage: fit the colour profile along the boundary's normal with a rounded product's dark limb (radiance rising as the square root of the distance from its outline); pixels just outside the mask that it covers more than half of join it, and boundary pixels take its share where larger (`limb_growth`).")

    references: int = option(8, "Other views (same turntable position, other cameras) whose median forms each view's plate background.", min=1, max=24)
    threshold: float = option(4.5, "Colour difference (CIE Lab units, lightness weighted by `lightness_weight`) above which a pixel is product.", min=1.0, max=100.0)
    lightness_weight: float = option(1.0, "Weight of the lightness difference against the chroma difference (shadows and shading change lightness most).", min=0.0, max=2.0)
    grabcut_iterations: int = option(0, "GrabCut refinement iterations in the product's box (0: no refinement).", min=0, max=10)
    min_area_fraction: float = option(0.15, "Components smaller than this fraction of the largest are dropped.", min=0.0, max=1.0)
    hull_consistency: bool = option(True, "Keep only what the views agree on: a coarse hull carved from generous masks bounds every view's mask.")
    consistency_voxel_mm: float = option(2.0, "Voxel of the coarse consistency hull, mm.", min=0.5, max=10.0)
    work_scale: float = option(0.5, "Scale at which the background model and differences are computed (GrabCut runs at full size).", min=0.1, max=1.0)


def segment_clean_plate(capture: Capture, cfg: SegmentConfig, images: dict[str, np.ndarray],
                        realign: frozenset[str] | set[str] = frozenset(),
                        coverage: dict[str, BoundaryCoverage] | None = None) -> dict[str, np.ndarray]:
    """Masks of every view of a capture that has its empty-rig images (``background/``).

    realign : cameras whose empty-rig images no longer line up with their views (moved since
        calibration): their backgrounds are registered to each image first
        (`register_background`).
    coverage : when given (and ``cfg.coverage``), filled with each view's `BoundaryCoverage`
        (views with an exactly aligned background and a product only).
    """
    want = coverage is not None and cfg.coverage

    def one(v: View) -> tuple[np.ndarray, BoundaryCoverage | None]:
        bg = v.read_background()
        if v.camera in realign:
            bg = register_background(images[v.name], bg, capture.aruco_dictionary)
            if bg is None:  # cannot line it up: a mask from it would be the misregistration
                return np.zeros((v.height, v.width), bool), None
            return clean_plate_matte(images[v.name], bg, cfg, tolerance_px=1, coverage=False)
        return clean_plate_matte(images[v.name], bg, cfg, coverage=want)

    # OpenCV releases the interpreter lock: the views run side by side.
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = dict(zip((v.name for v in capture.views), pool.map(one, capture.views)))
    if want:
        coverage.update({name: cov for name, (_, cov) in results.items() if cov is not None})
    return {name: m for name, (m, _) in results.items()}


def uses_clean_plate(capture: Capture, cfg: SegmentConfig) -> bool:
    """Whether `segment_capture` differences against the empty rig's images for ``capture``."""
    return cfg.background != "model" and all(v.background_path is not None for v in capture.views)


def segment_capture(capture: Capture, cfg: SegmentConfig, images: dict[str, np.ndarray] | None = None,
                    realign: frozenset[str] | set[str] = frozenset(),
                    coverage: dict[str, BoundaryCoverage] | None = None) -> dict[str, np.ndarray]:
    """Bool product mask for every view of ``capture`` (view name -> (h, w) bool).

    realign : cameras that moved since calibration (their empty-rig images are registered
        to the views first; clean-plate segmentation only).
    coverage : filled with the views' boundary coverage where the clean-plate segmentation
        measures it (`segment_clean_plate`); left empty for modelled backgrounds.

    Raises `SegmentationError` when no view shows a product.
    """
    images = images if images is not None else {v.name: v.read_image() for v in capture.views}
    if cfg.background == "clean_plate" and not uses_clean_plate(capture, cfg):
        missing = [v.name for v in capture.views if v.background_path is None]
        raise SegmentationError(
            f"segmentation 'clean_plate' needs the empty rig's image of every view in {capture.root / 'background'}; "
            f"missing for {len(missing)} view(s): {', '.join(missing[:6])}{' ...' if len(missing) > 6 else ''}")
    if uses_clean_plate(capture, cfg):
        masks = segment_clean_plate(capture, cfg, images, realign, coverage)
        if not any(m.any() for m in masks.values()):
            raise SegmentationError(
                f"no product found in any of the {len(masks)} views of {capture.root}: every image matches "
                "its view of the empty rig (is the plate empty?)")
        return masks
    masks = segment_modelled_background(capture, cfg, images)
    if not any(m.any() for m in masks.values()):
        raise SegmentationError(
            f"no product found in any of the {len(masks)} views of {capture.root}: every image matches "
            "the backdrop and plate (is the plate empty?)"
        )
    return masks
