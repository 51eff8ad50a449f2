"""The classifier cascade at inference: onnxruntime only (no torch).

    cascade = Cascade.load()                   # pipeline/classify/models, checksums verified
    result = cascade.classify(silhouettes)     # {'front': bool array, 'right': ..., 'top': ..., 'bottom': ...}

The network reads the standardised silhouettes, the PCA symmetry measures and (models whose
manifest has a ``profile`` entry) the silhouettes' profile curves (`preprocess.profile_curves`).
A manifest with a ``profile_net`` entry adds the cascade's second network, which reads the
profile curves alone and gives the first level of the bottle families; `fuse_first_level`
joins its odds to the shared network's.
Stages (paper, section 3.3): (1) catalogable or not, from the silhouettes and the PCA
symmetry measures; (2) macro family and first-level features; (3) second-level features,
among the codes the catalog holds under the chosen first level. Products whose top and
bottom silhouettes are circles, and whose front and side silhouettes are as wide at every
height, take the rotational path: families 04/05 only, modeled by revolving the measured
profile (a tube whose crimp is no wider than its body has a circle for its top outline too,
but its side view narrows to the crimp's thickness). Confidences are softmax probabilities after temperature
scaling (fitted on the validation split); a product whose confidence at any stage falls
below the threshold is flagged ``needs_review``; every result lists the most likely candidates
(``candidates``, three by default, five in the classify stage) for the measurement to verify.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.classify import labels, preprocess, section
from pipeline.classify.errors import ClassifierModelError, ModelChecksumError, ViewsInputError

MODELS_DIR = Path(__file__).with_name("models")
MANIFEST = "MANIFEST.json"
ROTATIONAL_FAMILIES = ("04", "05")


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_manifest(models_dir: Path = MODELS_DIR, verify: bool = True) -> dict[str, Any]:
    """MANIFEST.json of a model folder; with `verify`, every model file's size and sha256 checked."""
    models_dir = Path(models_dir)
    path = models_dir / MANIFEST
    if not path.is_file():
        raise ClassifierModelError(f"{path} is missing: no classifier models in {models_dir} (run `station train`)")
    try:
        man = json.loads(path.read_text())
        files = man["files"]
    except (OSError, ValueError, KeyError) as exc:
        raise ClassifierModelError(f"{path} is not a classifier manifest (expected JSON with 'files'): {exc}") from exc
    if verify:
        for name, meta in files.items():
            f = models_dir / name
            if not f.is_file():
                raise ClassifierModelError(f"model file {f} listed in {path} is missing")
            got = sha256(f)
            if got != meta["sha256"]:
                raise ModelChecksumError(
                    f"model file {f} has sha256 {got}, but {path} expects {meta['sha256']}: refusing a model "
                    f"that is not the one trained and recorded")
    return man


def softmax(z: np.ndarray, t: float = 1.0) -> np.ndarray:
    z = np.asarray(z, np.float64) / t
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


@dataclass
class Classification:
    catalogable: bool | None
    archetype: str | None
    first_level: str | None
    rotational: bool
    confidence: dict[str, float]
    needs_review: bool
    candidates: list[dict[str, Any]]
    probabilities: dict[str, dict[str, float]] = field(default_factory=dict)
    features: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"catalogable": self.catalogable, "archetype": self.archetype, "first_level": self.first_level,
                "rotational": self.rotational, "confidence": self.confidence, "needs_review": self.needs_review,
                "candidates": self.candidates, "probabilities": self.probabilities, "features": self.features}


PROFILE_FAMILIES = ("04", "05")  # bottles: the first level counts the profiles


def profile_neighbours(code: str, codes: tuple[str, ...] | list[str]) -> list[str]:
    """For a bottle (`PROFILE_FAMILIES`), the codes of ``codes`` with the same apical part
    (second level) on one profile more or fewer; none for other families."""
    if code[:2] not in PROFILE_FAMILIES:
        return []
    out = []
    for step in (-1, 1):
        n = f"{code[:2]}{int(code[2:4]) + step:02d}{code[4:]}"
        if int(code[2:4]) + step >= 1 and n in codes:
            out.append(n)
    return out


def fuse_first_level(p_fl: np.ndarray, fl_classes: list[str] | tuple[str, ...], p_profile: np.ndarray,
                     profile_classes: list[str] | tuple[str, ...], weight: float) -> np.ndarray:
    """The shared network's first-level probabilities with the profile network's read in: the
    shared network keeps the probability of the profile network's classes together (the bottle
    families, against boxes and tubes, which the profile curves alone do not tell apart); within
    them P(class) is proportional to P_shared(class | bottle)^weight x P_profile(class) (a
    product of experts; weight 0: the profile network alone decides among its classes)."""
    p = np.array(p_fl, np.float64, copy=True)
    idx = np.array([list(fl_classes).index(c) for c in profile_classes])
    mass = float(p[idx].sum())
    if mass <= 0:
        return p
    cond = np.clip(p[idx] / mass, 1e-12, None)
    q = np.clip(np.asarray(p_profile, np.float64), 1e-12, None)
    lg = weight * np.log(cond) + np.log(q)
    f = np.exp(lg - lg.max())
    p[idx] = mass * f / f.sum()
    return p


class Cascade:
    """The shipped classifier (an ONNX model with one output per stage) and its manifest."""

    def __init__(self, models_dir: Path, manifest: dict[str, Any], threshold: float = 0.8,
                 rotational_iou: float = 0.95, candidates: int = 3, family_candidates: bool = False,
                 neighbour_candidates: int = 0, rotational_spread: float = preprocess.ROTATIONAL_SPREAD):
        import onnxruntime as ort  # the inference runtime, loaded only when a cascade is made

        self.n_candidates = candidates
        self.family_candidates = family_candidates
        self.neighbour_candidates = neighbour_candidates
        self.dir = Path(models_dir)
        self.manifest = manifest
        self.threshold = threshold
        self.rotational_iou = rotational_iou
        self.rotational_spread = rotational_spread
        self.size = int(manifest["input"])
        self.views = tuple(manifest["views"])
        self.stages = manifest["stages"]
        self.codes = tuple(manifest["codes"])
        self.profile = manifest.get("profile")
        if self.profile and (int(self.profile["channels"]), int(self.profile["samples"])) != (
                preprocess.PROFILE_CHANNELS, preprocess.PROFILE_SAMPLES):
            raise ClassifierModelError(f"{self.dir / MANIFEST} expects profile curves of {self.profile['channels']} x "
                                       f"{self.profile['samples']}, this station computes {preprocess.PROFILE_CHANNELS} x "
                                       f"{preprocess.PROFILE_SAMPLES}: train the model again")
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1  # one small network per product: threads only wait on each other
        so.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(self.dir / manifest["model"]), so, providers=["CPUExecutionProvider"])
        self.outputs = [o.name for o in self.session.get_outputs()]
        # the second network (manifest ``profile_net``): the bottles' first level from the profile curves
        self.profile_net = manifest.get("profile_net")
        self.profile_session = None
        if self.profile_net:
            lacking = [k for k in ("model", "output", "classes", "temperature", "weight") if k not in self.profile_net]
            if lacking:
                raise ClassifierModelError(f"{self.dir / MANIFEST}: its profile_net entry lacks {', '.join(lacking)} "
                                           f"(expected the record `station train` writes)")
            unknown = [c for c in self.profile_net["classes"] if c not in self.stages["first_level"]["classes"]]
            if unknown:
                raise ClassifierModelError(f"{self.dir / MANIFEST}: the profile network's classes {', '.join(unknown)} "
                                           f"are not first-level classes of the cascade")
            self.profile_session = ort.InferenceSession(str(self.dir / self.profile_net["model"]), so,
                                                        providers=["CPUExecutionProvider"])

        # the section cue (manifest ``section``): superellipse against rectangle from the top view
        self.section = None
        if manifest.get("section"):
            try:
                self.section = section.SectionCue.from_manifest(manifest["section"])
            except (KeyError, ValueError) as exc:
                raise ClassifierModelError(f"{self.dir / MANIFEST}: its section entry is not the record `station train` "
                                           f"writes: {exc}") from exc

    @classmethod
    def load(cls, models_dir: Path = MODELS_DIR, **kw: Any) -> "Cascade":
        return cls(Path(models_dir), load_manifest(models_dir, verify=True), **kw)

    # -- raw network ---------------------------------------------------------------------
    def inputs(self, sils: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, dict[str, np.ndarray]]:
        """(image (1, views, size, size), features (1, F), profile curves (1, C, L), canvases) of one
        product's silhouettes."""
        missing = [v for v in self.views if v not in sils]
        if missing:
            raise ViewsInputError(f"silhouettes of views {', '.join(missing)} are missing; the classifier needs "
                                  f"{', '.join(self.views)}")
        for v in self.views:
            if not np.any(sils[v]):
                raise ViewsInputError(f"the {v} silhouette is empty: no product in that view")
        cans, feats = preprocess.product_inputs(sils)
        img = np.stack([preprocess.to_input(cans[v], self.size) for v in self.views])[None].astype(np.float32)
        prof = preprocess.condition_profiles(preprocess.profile_curves(sils)[None])
        return img, feats[None].astype(np.float32), prof, cans

    def logits_batch(self, images: np.ndarray, feats: np.ndarray, profiles: np.ndarray | None = None) -> dict[str, np.ndarray]:
        feeds = {"image": images.astype(np.float32), "features": feats.astype(np.float32)}
        if self.profile:
            if profiles is None:
                raise ValueError("this model reads the profile curves as well: pass `profiles`")
            feeds["profiles"] = np.asarray(profiles, np.float32)
        out = dict(zip(self.outputs, self.session.run(self.outputs, feeds)))
        if self.profile_session is not None:
            if profiles is None:
                raise ValueError("this cascade's profile network reads the profile curves: pass `profiles`")
            name = self.profile_net["output"]
            out[name] = self.profile_session.run([name], {"profiles": np.asarray(profiles, np.float32)})[0]
        return out

    # -- the cascade ---------------------------------------------------------------------
    def _rotational_test(self, cans: dict[str, np.ndarray] | None,
                         profiles: np.ndarray | None) -> tuple[float, float, float, bool]:
        """(top circle IoU, bottom circle IoU, front-side spread, rotational): circular top and
        bottom canvases (none: not rotational) and front and side silhouettes as wide at every
        height (no profiles: the top and bottom alone decide)."""
        rot_top = preprocess.circle_iou(cans["top"] > 0) if cans is not None else 0.0
        rot_bot = preprocess.circle_iou(cans["bottom"] > 0) if cans is not None else 0.0
        spread = preprocess.front_side_spread(profiles) if profiles is not None else 0.0
        rotational = min(rot_top, rot_bot) >= self.rotational_iou and spread <= self.rotational_spread
        return rot_top, rot_bot, spread, rotational

    def _first_level_probabilities(self, logits: dict[str, np.ndarray], rotational: bool) -> np.ndarray:
        """The first level's calibrated probabilities, with the profile network's read in (where
        the manifest has one and its logits are given) and, on the rotational path, only the
        families with circular sections left."""
        st = self.stages
        fl_classes = st["first_level"]["classes"]
        p_fl = softmax(logits["first_level"], st["first_level"]["temperature"])
        pn = self.profile_net
        if pn and pn["output"] in logits:
            p_fl = fuse_first_level(p_fl, fl_classes, softmax(logits[pn["output"]], pn["temperature"]),
                                    pn["classes"], pn["weight"])
        if rotational:  # the rotational path: only families with circular sections
            mask = np.array([c[:2] in ROTATIONAL_FAMILIES for c in fl_classes], float)
            p_fl = p_fl * mask
            p_fl = p_fl / max(p_fl.sum(), 1e-12)
        return p_fl

    def _section_cue(self, p_fl: np.ndarray, fl_classes, support: Any) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(the section cue's kind probabilities, its features), or (None, None) where it is not
        consulted: no cue in the manifest, no support function, or 0401 and 0201 together under
        `section.MIN_MASS` (or no box left)."""
        if (self.section is not None and support is not None and section.BOTTLE_FIRST_LEVEL in fl_classes
                and section.BOX_FIRST_LEVEL in fl_classes):
            box = p_fl[fl_classes.index(section.BOX_FIRST_LEVEL)]
            pair = p_fl[fl_classes.index(section.BOTTLE_FIRST_LEVEL)] + box
            if pair >= section.MIN_MASS and box > 1e-6:  # (the rotational path leaves boxes none)
                h = support() if callable(support) else support
                sfeat = section.features(np.asarray(h, np.float64))
                return self.section.probabilities(sfeat), sfeat
        return None, None

    def _second_level_conditionals(self, p_sl: np.ndarray, fl_classes,
                                   sl_classes) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """(P(second level | first level), which second levels the catalog holds) for every
        first level: the second level's probabilities among the codes under it."""
        cond: dict[str, np.ndarray] = {}
        valid: dict[str, np.ndarray] = {}
        for fl in fl_classes:
            codes_here = [c[4:] for c in self.codes if c[:4] == fl]
            valid[fl] = np.array([s in codes_here for s in sl_classes], bool)
            q = p_sl * valid[fl]
            cond[fl] = q / max(q.sum(), 1e-12)
        return cond, valid

    def _candidates(self, joint: list[tuple[float, str | None]]) -> list[tuple[float, str | None]]:
        """The listed candidates (p, code) from the sorted joint list: the `n_candidates` most
        likely, then (``family_candidates``) the likeliest of every other macro family, then
        (``neighbour_candidates``) the first candidates' profile-count neighbours."""
        top = joint[:self.n_candidates]
        if self.family_candidates:
            # and the most likely code of every macro family the first ones leave out, so that
            # a fit can still put the product into the right family
            seen = {c[:2] for _, c in top if c}
            for p, c in joint[self.n_candidates:]:
                if c and c[:2] not in seen:
                    seen.add(c[:2])
                    top.append((p, c))
        if self.neighbour_candidates:
            # and the profile-count neighbours of the first ones: the same family and apical part
            # with one profile more or fewer (the cascade's commonest error)
            listed = {c for _, c in top}
            prob = {c: q for q, c in joint}
            for _, c in [t for t in top if t[1]][:self.neighbour_candidates]:
                for n in profile_neighbours(c, self.codes):
                    if n not in listed:
                        listed.add(n)
                        top.append((prob.get(n, 0.0), n))
        return top

    def decide(self, logits: dict[str, np.ndarray], cans: dict[str, np.ndarray] | None = None,
               feats: np.ndarray | None = None, profiles: np.ndarray | None = None,
               support: Any = None) -> Classification:
        """Cascade decision for one product from its raw logits (1-D per stage); `cans` (the
        canvases) and `profiles` (its (C, L) profile curves) for the rotational test, which
        without canvases fails and without profiles reads the top and bottom alone; `support`
        (the top view's support function, `section.support_function`, or a callable giving it)
        for the section cue, consulted where 0401 and 0201 together hold `section.MIN_MASS`."""
        st = self.stages
        p_cat = softmax(logits["catalogable"], st["catalogable"]["temperature"])
        cat_classes = st["catalogable"]["classes"]
        p_yes = float(p_cat[cat_classes.index(labels.CATALOGABLE)])
        rot_top, rot_bot, spread, rotational = self._rotational_test(cans, profiles)
        fl_classes = st["first_level"]["classes"]
        p_fl = self._first_level_probabilities(logits, rotational)
        sl_classes = st["second_level"]["classes"]
        p_sl = softmax(logits["second_level"], st["second_level"]["temperature"])
        q_section, sfeat = self._section_cue(p_fl, fl_classes, support)
        cond, valid = self._second_level_conditionals(p_sl, fl_classes, sl_classes)
        if q_section is not None:
            p_fl, cond[section.BOX_FIRST_LEVEL] = section.fuse(p_fl, list(fl_classes), cond[section.BOX_FIRST_LEVEL],
                                                               list(sl_classes), q_section)
        joint = _joint_candidates(p_yes, p_fl, cond, valid, fl_classes, sl_classes)
        candidates = [{"archetype": c, "catalogable": c is not None, "p": round(float(p), 4)}
                      for p, c in self._candidates(joint)]
        catalogable = p_yes >= 0.5
        conf = {"catalogable": round(max(p_yes, 1 - p_yes), 4)}
        code = fl = None
        if catalogable:
            code, fl, conf["first_level"], conf["second_level"] = _likeliest_code(p_fl, cond, fl_classes, sl_classes)
        needs_review = min(conf.values()) < self.threshold
        probs = {"catalogable": _rounded(cat_classes, p_cat), "first_level": _rounded(fl_classes, p_fl),
                 "second_level": _rounded(sl_classes, p_sl)}
        fdict = _decision_features(rot_top, rot_bot, spread if profiles is not None else None, q_section, sfeat, feats)
        return Classification(catalogable, code, fl, bool(rotational and catalogable), conf, needs_review,
                              candidates, probs, fdict)

    def classify(self, sils: dict[str, np.ndarray], mm_per_px: float = section.MM_PER_PX) -> Classification:
        """The cascade on one product's silhouettes (`mm_per_px`: their scale, which the section cue
        reads the top view at)."""
        img, feats, prof, cans = self.inputs(sils)
        lo = self.logits_batch(img, feats, prof)
        return self.decide({k: v[0] for k, v in lo.items()}, cans, feats, prof[0],
                           lambda: section.support_function(sils["top"], mm_per_px))


def _joint_candidates(p_yes: float, p_fl: np.ndarray, cond: dict[str, np.ndarray], valid: dict[str, np.ndarray],
                      fl_classes, sl_classes) -> list[tuple[float, str | None]]:
    """Every code the catalog holds, and not catalogable (None), with its joint probability
    P(code) = P(catalogable) P(first level) P(second level | first level), most likely first."""
    joint: list[tuple[float, str | None]] = [(1 - p_yes, None)]
    for i, fl in enumerate(fl_classes):
        q, m = cond[fl], valid[fl]
        for j, s in enumerate(sl_classes):
            if m[j]:
                joint.append((p_yes * p_fl[i] * q[j], fl + s))
    joint.sort(key=lambda t: -t[0])
    return joint


def _likeliest_code(p_fl: np.ndarray, cond: dict[str, np.ndarray], fl_classes,
                    sl_classes) -> tuple[str, str, float, float]:
    """(code, first level, first-level confidence, second-level confidence) of the likeliest
    first level and, under it, the likeliest second level."""
    i = int(np.argmax(p_fl))
    fl = fl_classes[i]
    q = cond[fl]
    j = int(np.argmax(q))
    return fl + sl_classes[j], fl, round(float(p_fl[i]), 4), round(float(q[j]), 4)


def _rounded(classes, p: np.ndarray) -> dict[str, float]:
    """A stage's probabilities by class, to four places."""
    return {c: round(float(x), 4) for c, x in zip(classes, p)}


def _decision_features(rot_top: float, rot_bot: float, spread: float | None, q_section: np.ndarray | None,
                       sfeat: np.ndarray | None, feats: np.ndarray | None) -> dict[str, Any]:
    """The measures the decision read (a result's ``features``): the circle IoUs of the top and
    bottom, the front-side spread (where the profiles were given), the section cue's features and
    kind probabilities (where it was consulted) and the symmetry measures (where given)."""
    fdict = {"top_circle_iou": round(rot_top, 4), "bottom_circle_iou": round(rot_bot, 4)}
    if spread is not None:
        fdict["front_side_spread"] = round(float(spread), 4)
    if q_section is not None:
        fdict["section"] = {"features": dict(zip(section.FEATURES, (round(float(x), 4) for x in sfeat))),
                            "p": {k: round(float(x), 4) for k, x in zip(section.KINDS, q_section)}}
    if feats is not None:
        fdict["symmetry"] = [round(float(x), 4) for x in np.ravel(feats)]
    return fdict
