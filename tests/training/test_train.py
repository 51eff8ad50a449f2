"""A small real training run (torch, from the `train` extra that set-up installs)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch


def test_small_training_run_exports_a_matching_onnx(tmp_path):
    from pipeline.classify import preprocess
    from pipeline.classify.runtime import Cascade, ModelChecksumError
    from training import dataset, train

    npz = dataset.generate(tmp_path / "data", seed=3, per_first_level=1, negatives=7, variants=1, log=None)
    man = train.train(npz, tmp_path / "models", epochs=1, size=32, width=0.25, batch=16, log=lambda m: None)
    assert man["training"]["data_seed"] == 3 and man["files"]["cascade.onnx"]["bytes"] > 10_000
    cas = Cascade.load(tmp_path / "models")
    # onnxruntime and torch agree
    import onnxruntime as ort

    from training.net import MobileNetV3Small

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
    from training import dataset, train

    npz = dataset.generate(tmp_path / "data", seed=3, per_first_level=1, negatives=7, variants=1, log=None)
    a = train.train(npz, tmp_path / "a", epochs=2, size=32, width=0.25, batch=8, log=lambda m: None)
    b = train.train(npz, tmp_path / "b", epochs=2, size=32, width=0.25, batch=8, log=lambda m: None)
    c = train.train(npz, tmp_path / "c", epochs=2, size=32, width=0.25, batch=8, seed=1, log=lambda m: None)
    assert a["training"]["steps"] == b["training"]["steps"] > 0 and not a["training"]["stopped_early"]
    assert a["files"]["cascade.onnx"]["sha256"] == b["files"]["cascade.onnx"]["sha256"]
    assert [h["loss"] for h in a["training"]["history"]] == [h["loss"] for h in b["training"]["history"]]
    # and the seed matters: another seed is another network
    assert c["files"]["cascade.onnx"]["sha256"] != a["files"]["cascade.onnx"]["sha256"]


def test_profile_network_trains_exports_and_joins_the_cascade(tmp_path):
    """The cascade's second network: trained on its own profile curves, exported, verified by
    checksum, and read into the first-level probabilities of the bottle classes only."""
    import onnxruntime as ort

    from pipeline.classify import preprocess
    from pipeline.classify.runtime import Cascade, ModelChecksumError, softmax
    from training import dataset, profile_net, train
    from training.net import ProfileNet

    prof = dataset.generate_profiles(tmp_path / "prof", seed=5, per_first_level=3, families=("04", "05"), log=None)
    d = np.load(prof)
    assert d["profiles"].shape == (24, preprocess.PROFILE_CHANNELS, preprocess.PROFILE_SAMPLES)
    assert {str(c)[:2] for c in d["code"]} == {"04", "05"} and set(d["split"]) <= {"train", "val", "test"}
    # the curves are those of the shared network's renderings of the same product (front and right views)
    spec = next(s for s in dataset.plan(5, 3, 0) if s.code and s.code[:2] == "04")
    full = dataset.render_product(spec, 1, upright_first=False)[0]["profiles"]
    np.testing.assert_allclose(d["profiles"][0], full, atol=1e-6)
    entry = profile_net.train_profile_net(prof, tmp_path / "models", epochs=1, batch=4, log=lambda m: None)
    assert entry["classes"] == list(profile_net.profile_classes()) and entry["temperature"] > 0
    again = profile_net.train_profile_net(prof, tmp_path / "again", epochs=1, batch=4, log=lambda m: None)
    assert again["sha256"] == entry["sha256"]  # deterministic
    # onnxruntime and torch agree on the exported network
    net = ProfileNet(preprocess.PROFILE_CHANNELS, preprocess.PROFILE_SAMPLES, 8).eval()
    P = preprocess.condition_profiles(d["profiles"][:3])
    path = tmp_path / "check.onnx"
    torch.onnx.export(net, (torch.from_numpy(P),), str(path), input_names=["profiles"], output_names=["out"],
                      dynamic_axes={"profiles": {0: "n"}}, opset_version=17, dynamo=False)
    with torch.no_grad():
        ref = net(torch.from_numpy(P)).numpy()
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"profiles": P})[0]
    np.testing.assert_allclose(got, ref, atol=1e-5)
    # joined to a shared network: the cascade runs both
    npz = dataset.generate(tmp_path / "data", seed=3, per_first_level=3, negatives=7, variants=1, log=None)
    man = train.train(npz, tmp_path / "models", epochs=1, size=32, width=0.25, batch=16, log=lambda m: None)
    man["files"][entry["model"]] = {"sha256": entry.pop("sha256"), "bytes": entry.pop("bytes")}
    man["profile_net"] = {**entry, "weight": 0.0}
    (tmp_path / "models" / "MANIFEST.json").write_text(json.dumps(man))
    fusion = profile_net.choose_fusion_weight(tmp_path / "models", npz)
    assert fusion["weight"] in profile_net.FUSION_WEIGHTS and len(fusion["validation"]) == len(profile_net.FUSION_WEIGHTS)
    cas = Cascade.load(tmp_path / "models")
    data = dataset.load(npz)
    X, F, Pb = train.make_batch(data["images"][:2], None, 32, data["profiles"][:2])
    lo = cas.logits_batch(X, F, Pb)
    assert lo[entry["output"]].shape == (2, 8)
    with pytest.raises(ValueError, match="profile"):
        cas.logits_batch(X, F, None)
    res = cas.decide({k: v[0] for k, v in lo.items()})
    p = res.probabilities["first_level"]
    shared = softmax(lo["first_level"][0], man["stages"]["first_level"]["temperature"])
    classes = man["stages"]["first_level"]["classes"]
    bottles = [i for i, c in enumerate(classes) if c[:2] in ("04", "05")]
    # the shared network's bottle mass is kept; within it, weight 0: the profile network's odds
    assert abs(sum(p[classes[i]] for i in bottles) - shared[bottles].sum()) < 2e-3
    q = softmax(lo[entry["output"]][0], entry["temperature"])
    for k, i in enumerate(bottles):
        assert abs(p[classes[i]] - shared[bottles].sum() * q[k]) < 2e-3
    for i, c in enumerate(classes):
        if i not in bottles:
            assert abs(p[c] - shared[i]) < 1e-3
    # a tampered profile network is refused
    with open(tmp_path / "models" / entry["model"], "ab") as fh:
        fh.write(b"\0")
    with pytest.raises(ModelChecksumError, match="profile.onnx"):
        Cascade.load(tmp_path / "models")


def test_profile_ensemble_averages_its_members_and_does_not_depend_on_the_processes(tmp_path):
    import onnxruntime as ort

    from pipeline.classify import preprocess
    from training import dataset, profile_net

    prof = dataset.generate_profiles(tmp_path / "prof", seed=5, per_first_level=3, families=("04", "05"), log=None)
    one = profile_net.train_profile_net(prof, tmp_path / "one", epochs=1, batch=4, log=lambda m: None)
    lines: list[str] = []
    two = profile_net.train_profile_net(prof, tmp_path / "two", epochs=1, batch=4, members=2, workers=2, log=lines.append)
    # the side-by-side networks' progress comes back to the caller's log
    assert any("profile network 1/2, epoch 1/1" in m for m in lines) and any("2/2, epoch 1/1" in m for m in lines)
    seq = profile_net.train_profile_net(prof, tmp_path / "seq", epochs=1, batch=4, members=2, workers=1, log=lambda m: None)
    assert two["sha256"] == seq["sha256"]  # the same networks whether trained side by side or one after the other
    assert two["members"] == 2 and two["parameters"] == 2 * one["parameters"]
    assert two["training"]["processes"] == 2 and [m["torch_seed"] for m in two["training"]["members"]] == [0, 1]
    # the first member is the single network of the same seed; the ensemble's logits are the members' mean
    losses = lambda e, k: [(h["loss"], h["val"]) for h in e["training"]["members"][k]["history"]]
    assert losses(two, 0) == losses(one, 0)
    P = preprocess.condition_profiles(np.load(prof)["profiles"][:5])
    run = lambda d: ort.InferenceSession(str(d / "profile.onnx"), providers=["CPUExecutionProvider"]).run(
        None, {"profiles": P})[0]
    got, first = run(tmp_path / "two"), run(tmp_path / "one")
    second = profile_net.train_profile_net(prof, tmp_path / "s1", seed=1, epochs=1, batch=4, log=lambda m: None)
    assert losses(second, 0) == losses(two, 1)
    np.testing.assert_allclose(got, (first + run(tmp_path / "s1")) / 2, atol=1e-5)
    with pytest.raises(ValueError, match="members"):
        profile_net.train_profile_net(prof, tmp_path / "none", members=0, log=lambda m: None)


def test_profile_members_are_kept_and_a_later_run_adds_to_them(tmp_path):
    from training import dataset, profile_net

    prof = dataset.generate_profiles(tmp_path / "prof", seed=5, per_first_level=3, families=("04", "05"), log=None)
    quiet = lambda m: None  # noqa: E731
    profile_net.train_profile_net(prof, tmp_path / "run", epochs=1, batch=4, members=2, log=quiet)
    assert sorted(p.name for p in (tmp_path / "run").glob("profile_member_*.npz")) == [
        "profile_member_0.npz", "profile_member_1.npz"]
    lines: list[str] = []
    three = profile_net.train_profile_net(prof, tmp_path / "run", epochs=1, batch=4, members=3, log=lines.append)
    assert sum("reusing" in m for m in lines) == 2 and any("profile network 3/3, epoch 1/1" in m for m in lines)
    assert not any("profile network 1/3, epoch" in m for m in lines)
    assert [bool(m.get("reused")) for m in three["training"]["members"]] == [True, True, False]
    # the same ONNX model as three networks trained from scratch
    fresh = profile_net.train_profile_net(prof, tmp_path / "fresh", epochs=1, batch=4, members=3, log=quiet)
    assert fresh["sha256"] == three["sha256"]
    # other settings, or a damaged file, train the member again
    lines.clear()
    (tmp_path / "run" / "profile_member_1.npz").write_bytes(b"not an npz")
    again = profile_net.train_profile_net(prof, tmp_path / "run", epochs=1, batch=4, members=2, log=lines.append)
    assert sum("reusing" in m for m in lines) == 1 and any("profile network 2/2, epoch 1/1" in m for m in lines)
    curve = lambda e: [(h["loss"], h["val"]) for h in e["training"]["members"][1]["history"]]  # noqa: E731
    assert curve(again) == curve(fresh)
    lines.clear()
    hulled = profile_net.train_profile_net(prof, tmp_path / "run", epochs=2, batch=4, members=2, hull=0.5,
                                     log=lines.append)
    assert not any("reusing" in m for m in lines)
    # another hull share is another training: exact curves give another network
    lines.clear()
    exact = profile_net.train_profile_net(prof, tmp_path / "run", epochs=2, batch=4, members=2, hull=0.0, log=lines.append)
    assert not any("reusing" in m for m in lines)
    assert hulled["training"]["hull"] == 0.5 and exact["training"]["hull"] == 0.0
    assert exact["sha256"] != hulled["sha256"]


def test_fuse_first_level_keeps_the_bottle_mass_and_weighs_the_experts():
    from pipeline.classify.runtime import fuse_first_level

    classes = ["0201", "0401", "0402", "0501"]
    p = np.array([0.4, 0.3, 0.2, 0.1])
    q = np.array([0.1, 0.1, 0.8])
    f0 = fuse_first_level(p, classes, q, ["0401", "0402", "0501"], 0.0)
    np.testing.assert_allclose(f0, [0.4, 0.06, 0.06, 0.48])
    f1 = fuse_first_level(p, classes, q, ["0401", "0402", "0501"], 1.0)
    w = np.array([0.3 * 0.1, 0.2 * 0.1, 0.1 * 0.8])
    np.testing.assert_allclose(f1, np.r_[0.4, 0.6 * w / w.sum()])
    assert abs(f1.sum() - 1) < 1e-12


def test_station_train_runs_both_networks_and_resumes_a_trained_shared_network(tmp_path):
    """`station train` end to end on a tiny run: the shared network, the profile network, the
    fusion weight, the held-out evaluation, classifier.md and the installed models; a second run
    in the same folder reuses the shared network and trains the same profile network."""
    from pipeline.classify.runtime import Cascade, load_manifest
    from training import profile_net, run

    kw = dict(seed=3, per_first_level=3, negatives=7, heldout_seed=9, heldout_per_first_level=1, heldout_negatives=3,
              epochs=1, size=32, width=0.25, workers=1, profile_per_first_level=3, profile_epochs=1,
              section_per_kind=6)
    logs: list[str] = []
    man = run.run_training(tmp_path / "run", install_dir=tmp_path / "installed", log=logs.append, **kw)
    assert set(man["files"]) == {"cascade.onnx", "profile.onnx"}
    assert man["profile_net"]["weight"] in profile_net.FUSION_WEIGHTS and man["heldout"]["products"] == 12 + 3
    assert not any("reusing" in m for m in logs)
    inst = load_manifest(tmp_path / "installed")  # both files installed, checksums right
    assert inst["files"] == man["files"]
    Cascade.load(tmp_path / "installed")
    report = (tmp_path / "run" / "docs" / "classifier.md").read_text()
    assert "the profile network" in report and "P_profile(class)" in report
    # the section cue, calibrated on its own seed and recorded in the manifest and the report
    assert man["section"]["data_seed"] == 5 and man["section"]["per_kind"] == 6
    assert inst["section"] == man["section"] and Cascade.load(tmp_path / "installed").section is not None
    assert "The section cue" in report and "--section-per-kind 6" in report
    with pytest.raises(ValueError, match="section cue"):
        run.run_training(tmp_path / "other", log=logs.append, **{**kw, "heldout_seed": 5})
    logs.clear()
    again = run.run_training(tmp_path / "run", log=logs.append, **kw)
    assert any("reusing the shared network" in m for m in logs)
    assert again["files"] == man["files"]
    # other settings train the shared network again
    logs.clear()
    run.run_training(tmp_path / "run", log=logs.append, **{**kw, "epochs": 2, "profile_per_first_level": 0})
    assert not any("reusing" in m for m in logs)
    assert set(load_manifest(tmp_path / "run" / "models")["files"]) == {"cascade.onnx"}
