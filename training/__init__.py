"""Offline training of the classifier cascade (`station train`; torch from the ``train`` extra).

    dataset      the synthetic training and held-out sets: catalog products and not-catalogable
                 shapes rendered as the views stage renders them, their augmentations
    shapes       the not-catalogable shapes (the first stage's negative class)
    wear         boxes deformed as handled cartons come to the station
    hullview     top and bottom views as the station's visual hull shows them (the rig presets
                 of `sim.rig`)
    net          the networks in PyTorch (MobileNetV3-small with the profile branch, the profile
                 network)
    train        the shared network's training, temperature scaling, ONNX export
    profile_net  the profile network's training (its members kept for later runs), the fusion weight
    run          the whole `station train` run: data sets, both networks, section cue, evaluation, report
    section_fit  the section cue's calibration (its logistic model and the outlines it is fitted on)
    evaluate     the held-out evaluation with onnxruntime, its confidence intervals, confusion matrices
    report       ``classifier.md``: the template ``classifier_doc.md`` filled in from the manifest
    doc_template the template's tags, and the generated block that keeps a page's hand-written parts

The runtime the station runs lives in `pipeline.classify` (the cascade on onnxruntime, the
preprocessing, the section cue's features and fitted model, the shipped models); this package
imports it, `catalog` and `sim`, and nothing of the station's runtime imports this package.
"""
