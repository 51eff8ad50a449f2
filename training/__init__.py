"""Offline training of the classifier cascade (`station train`; torch from the ``train`` extra).

    dataset      the synthetic training and held-out sets: catalog products and not-catalogable
                 shapes rendered as the views stage renders them, their augmentations
    shapes       the not-catalogable shapes (the first stage's negative class)
    wear         boxes deformed as handled cartons come to the station
    hullview     top and bottom views as the station's visual hull shows them (the rig presets
                 of `sim.rig`)
    net          the networks in PyTorch (MobileNetV3-small with the profile branch, the profile
                 network)
    train        training, temperature scaling, ONNX export, the whole `station train` run
    section_fit  the section cue's calibration (its logistic model and the outlines it is fitted on)
    evaluate     the held-out evaluation with onnxruntime, confusion matrices, ``classifier.md``

The runtime the station runs lives in `pipeline.classify` (the cascade on onnxruntime, the
preprocessing, the section cue's features and fitted model, the shipped models); this package
imports it, `catalog` and `sim`, and nothing of the station's runtime imports this package.
"""
