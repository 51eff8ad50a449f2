"""The texture stage: the product's own appearance (its printed label) baked from the captured
images onto the clean parametric model.

    from pipeline.texture import TextureConfig, texture_model
    texture_model(Path("job"))     # reads job/model/, job/reconstruct/ and the capture, writes job/texture/

Outputs under ``job/texture/``: ``texture.png`` (sRGB, ``size`` px square), ``coverage.png``
(255 where a view saw the texel, 128 on the model but seen by none: filled from its neighbours,
0 off the model), ``model_textured.glb`` (the model with the texture as its PBR material's
baseColorTexture; metres, Y up) and ``stage.json``. The method and its figures: docs/texture.md.

The package's modules (this module re-exports their public names):

  `pipeline.texture.config`   `TextureConfig`, the stage's options;
  `pipeline.texture.errors`   `TextureError`;
  `pipeline.texture.surface`  texel -> surface: `texel_surface`, `TexelSurface`;
  `pipeline.texture.atlas`    a texture layout for a mesh without one: `chart_atlas`;
  `pipeline.texture.views`    the calibrated views (`BakeView`), the known lights (`Lighting`) and
                              each view's crop for the kernel (`prepare_view`);
  `pipeline.texture.kernel`   the per-view sampling kernel (numba);
  `pipeline.texture.bake`     `bake_texture`: sampling, gains, fusion, filling (`BakeResult`);
  `pipeline.texture.inputs`   the job's model, views and lights;
  `pipeline.texture.output`   texture.png and coverage.png;
  `pipeline.texture.stage`    `texture_model`: the stage on a job folder.
"""
from __future__ import annotations

from pipeline.texture.atlas import chart_atlas
from pipeline.texture.bake import BakeResult, bake_texture
from pipeline.texture.config import TextureConfig
from pipeline.texture.errors import TextureError
from pipeline.texture.stage import STAGE, texture_model
from pipeline.texture.surface import TexelSurface, texel_surface
from pipeline.texture.views import BakeView, Lighting

__all__ = ["TextureConfig", "TextureError", "texture_model", "bake_texture", "BakeResult", "BakeView", "Lighting",
           "chart_atlas", "texel_surface", "TexelSurface", "STAGE"]
