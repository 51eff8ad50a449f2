"""The classify stage: the CNN cascade that assigns an archetype code (paper, section 3.3).

    from pipeline.classify import ClassifyConfig, classify
    classify(Path("job"))        # reads job/views/, writes job/classify/

Outputs under ``job/classify/``: ``classification.json`` (catalogable, archetype, rotational,
per-stage confidence, needs_review, the candidates (the `candidates` most likely, the likeliest of
every other macro family and the profile-count neighbours), the probabilities of
every stage and the symmetry measures) and ``stage.json``.

The cascade runs with onnxruntime on the models shipped in ``pipeline/classify/models``
(``MANIFEST.json`` records their training seed, sizes, accuracy and sha256; a model whose
checksum does not match is refused). Training (``station train``, the ``training`` package, which
imports this one and is imported by nothing of the runtime) needs the ``train`` extra.

The package's modules (this module re-exports their public names):

  `pipeline.classify.config`       `ClassifyConfig`, the stage's options;
  `pipeline.classify.errors`       the stage's errors;
  `pipeline.classify.runtime`      the cascade at inference (`Cascade`, `Classification`, `load_manifest`);
  `pipeline.classify.cascades`     `cascade_for` (a config's cascade, loaded once) and `classify_silhouettes`;
  `pipeline.classify.silhouettes`  the views stage's silhouettes and scale (`read_silhouettes`, `views_scale`);
  `pipeline.classify.preprocess`   silhouettes to network inputs; `section`: the section cue;
  `pipeline.classify.labels`       the classes of the cascade's stages;
  `pipeline.classify.stage`        `classify`: the stage on a job folder and its files.
"""
from __future__ import annotations

from pipeline.classify import preprocess, section
from pipeline.classify.cascades import cascade_for, classify_silhouettes
from pipeline.classify.config import ClassifyConfig
from pipeline.classify.errors import ClassifierModelError, ClassifyError, ModelChecksumError, ViewsInputError
from pipeline.classify.runtime import MODELS_DIR, Cascade, Classification, load_manifest
from pipeline.classify.silhouettes import read_silhouettes, views_scale
from pipeline.classify.stage import STAGE, classify

__all__ = ["ClassifyConfig", "classify", "classify_silhouettes", "read_silhouettes", "views_scale", "Cascade", "Classification",
           "load_manifest", "ClassifyError", "ClassifierModelError", "ModelChecksumError", "ViewsInputError", "MODELS_DIR",
           "cascade_for", "preprocess", "section", "STAGE"]
