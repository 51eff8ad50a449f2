"""A small real training run (needs torch, the `train` extra; skipped without it)."""
from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")


def test_small_training_run_exports_a_matching_onnx(tmp_path):
    from pipeline.classify import dataset, preprocess, train
    from pipeline.classify.runtime import Cascade, ModelChecksumError

    npz = dataset.generate(tmp_path / "data", seed=3, per_first_level=1, negatives=7, variants=1, log=None)
    man = train.train(npz, tmp_path / "models", epochs=1, size=32, width=0.25, batch=16, log=lambda m: None)
    assert man["training"]["data_seed"] == 3 and man["files"]["cascade.onnx"]["bytes"] > 10_000
    cas = Cascade.load(tmp_path / "models")
    # onnxruntime and torch agree
    import onnxruntime as ort

    from pipeline.classify.net import MobileNetV3Small

    shape = (preprocess.PROFILE_CHANNELS, preprocess.PROFILE_SAMPLES)
    net = MobileNetV3Small(4, (2, 11, 4), 17, width=0.25, profile=shape).eval()
    train.export_onnx(net, tmp_path / "check.onnx", 32, shape)
    sess = ort.InferenceSession(str(tmp_path / "check.onnx"), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(0).random((3, 4, 32, 32), dtype=np.float32)
    f = np.random.default_rng(1).random((3, 17), dtype=np.float32)
    pr = np.random.default_rng(2).random((3,) + shape, dtype=np.float32)
    with torch.no_grad():
        ref = [t.numpy() for t in net(torch.from_numpy(x), torch.from_numpy(f), torch.from_numpy(pr))]
    got = sess.run(None, {"image": x, "features": f, "profiles": pr})
    for r, g in zip(ref, got):
        np.testing.assert_allclose(g, r, atol=1e-5)
    d = dataset.load(npz)
    assert d["profiles"].shape == (len(d["images"]),) + shape
    X, F, P = train.make_batch(d["images"][:4], None, 32, d["profiles"][:4])
    # no augmentation without a generator: the stored curves as the network reads them
    np.testing.assert_allclose(P, preprocess.condition_profiles(d["profiles"][:4]), atol=1e-6)
    lo = cas.logits_batch(X, F, P)
    assert set(lo) == set(train.HEADS) and lo["first_level"].shape == (4, len(man["stages"]["first_level"]["classes"]))
    assert all(np.isfinite(v).all() for v in lo.values())
    # a tampered manifest checksum is refused
    m = json.loads((tmp_path / "models" / "MANIFEST.json").read_text())
    m["files"]["cascade.onnx"]["sha256"] = "0" * 64
    (tmp_path / "models" / "MANIFEST.json").write_text(json.dumps(m))
    with pytest.raises(ModelChecksumError):
        Cascade.load(tmp_path / "models")


def test_training_is_reproducible(tmp_path):
    """The same data and seed train the same network: `station train` reruns are the shipped run."""
    from pipeline.classify import dataset, train

    npz = dataset.generate(tmp_path / "data", seed=3, per_first_level=1, negatives=7, variants=1, log=None)
    a = train.train(npz, tmp_path / "a", epochs=2, size=32, width=0.25, batch=8, log=lambda m: None)
    b = train.train(npz, tmp_path / "b", epochs=2, size=32, width=0.25, batch=8, log=lambda m: None)
    c = train.train(npz, tmp_path / "c", epochs=2, size=32, width=0.25, batch=8, seed=1, log=lambda m: None)
    assert a["training"]["steps"] == b["training"]["steps"] > 0 and not a["training"]["stopped_early"]
    assert a["files"]["cascade.onnx"]["sha256"] == b["files"]["cascade.onnx"]["sha256"]
    assert [h["loss"] for h in a["training"]["history"]] == [h["loss"] for h in b["training"]["history"]]
    # and the seed matters: another seed is another network
    assert c["files"]["cascade.onnx"]["sha256"] != a["files"]["cascade.onnx"]["sha256"]
