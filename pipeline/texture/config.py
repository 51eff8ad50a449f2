"""The texture stage's options (``[pipeline.texture]``)."""
from __future__ import annotations

from dataclasses import dataclass

from pipeline.stage import StageConfig, option

#: Sizes a texture may take, px (powers of two: what every viewer and GPU takes).
TEXTURE_SIZES = (256, 512, 1024, 2048, 4096)


@dataclass
class TextureConfig(StageConfig):
    """Settings of the texture stage."""

    size: int = option(2048, "Side of texture.png and coverage.png, px.", choices=TEXTURE_SIZES)
    bake_size: int = option(512, "Side of the texture the colours are baked at, px; resized to `size` when smaller "
                                  "(the captured images hold about 1.6 px per mm: a larger bake adds time, not detail).",
                            choices=TEXTURE_SIZES)
    max_views: int = option(4, "Views fused per texel: the best few by weight.", min=1, max=8)
    min_cos: float = option(0.15, "Smallest cosine between a texel's normal and its line of sight for a view to "
                                  "colour it (0.15: up to 81 degrees from head-on).", min=0.0, max=0.99)
    edge_falloff_px: float = option(6.0, "A view's weight falls linearly to 0 over this distance to the edge of the "
                                         "product's mask (and of the model's outline), px.", min=0.5, max=100.0)
    sharpness_weight: float = option(0.5, "How much the image's local gradient magnitude raises a view's weight "
                                          "(0: not at all).", min=0.0, max=5.0)
    depth_tolerance_mm: float = option(2.0, "A texel is seen by a camera when it lies at most this far behind the "
                                            "model's own depth there, mm.", min=0.05, max=50.0)
    blend_sigma: float = option(4.0, "Scale of the two-band blending, texels of the bake: colour coarser than this is "
                                     "the weighted mean of the views, finer detail the best views' alone.",
                                min=0.5, max=64.0)
    detail_power: float = option(8.0, "Exponent of the views' weights in the fine band: the higher, the more the best "
                                      "view alone gives the detail (seams stay blended where weights are alike).",
                                 min=1.0, max=64.0)
    shading: str = option("lights", "What is divided out of the colours: 'lights' (the diffuse shading of the rig's "
                                     "lights where rig.json describes them, else as 'exposure'), 'exposure' (each "
                                     "view's exposure alone) or 'none'.", choices=("lights", "exposure", "none"))
    image_transfer: str = option("gamma2.2", "How the cameras encode light in the 8-bit images: 'gamma2.2' (the "
                                             "simulated rig's cameras) or 'srgb'.", choices=("gamma2.2", "srgb"))
    specular: bool = option(True, "With the lights known: find the product's roughness from the views' agreement and "
                                  "take the lights' specular reflection out of the colours (glTF's dielectric, F0 0.04).")
    gain_correction: bool = option(True, "Estimate a gain per view by least squares over the texels several views see "
                                         "and divide it out before fusing.")
    highlight_tolerance: float = option(0.2, "A view whose colour at a texel is brighter than the texel's median by "
                                             "more than this fraction is dropped there (glossy highlights).",
                                        min=0.01, max=10.0)
    photo_consistency: bool = option(True, "Also drop a view darker than the texel's median by more than "
                                           "`highlight_tolerance` (3 or more views: misregistration, occlusion).")
    roughness: float = option(-1.0, "roughnessFactor of model_textured.glb's material (metallicFactor is 0); -1: the "
                                    "roughness the bake found (0.5 where it found none).", min=-1.0, max=1.0)
