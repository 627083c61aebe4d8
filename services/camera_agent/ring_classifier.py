"""Fingertip-ring classifier (paper III-B-1): blob colour attributes -> finger or clutter.

Model: OpenCV's random forest (`cv2.ml.RTrees`). Why this one:
- the attributes are heterogeneous (pixel counts per marker area, mean hue as cos/sin,
  fractions, a distance) and a forest needs no feature scaling or kernel tuning, unlike
  the SVM or the MLP;
- the classes are multi-modal (clutter is anything; a ring seen end-on or half-hidden
  looks different from one seen side-on), which trees split naturally;
- class probabilities come for free as the fraction of tree votes (`getVotes`), which the
  observation model needs (finger probabilities, clutter dropped); an SVM gives margins
  that need a separate calibration;
- training on ~9000 blobs takes a second; predicting the handful of blobs of a frame
  ~0.2 ms. 60 trees of depth <= 12 classify as well as 100 of depth 14 on the detector
  evaluation and halve the file (gzip YAML, ~230 KB).

Classes: 0..4 = FINGERS order (thumb, index, middle, ring, little), 5 = clutter. Class
priors are balanced (clutter blobs outnumber each finger ~7:1 in the training data).

The shipped default model (`default_classifier_path()`, `data/ring_classifier.yml.gz`) was
made with (~30 s: 600 frames x 2 cameras rendered over 24 seeded
backgrounds at 0.3..0.7 m, plus 60 background-only frames)::

    from common.hand_model import load_hand_model
    from services.camera_agent.ring_classifier import default_classifier_path
    from sim.training import train_from_renders
    clf = train_from_renders(load_hand_model(), seed=101, n_frames=600)
    clf.save(default_classifier_path())

i.e. `python -m sim.training --seed 101 --frames 600 --out <path>` (seed 101 is not an
evaluation seed; the detector evaluation uses seed 7).

The shipped default model uses the attributes before the light-free ones
(`features.BASE_BLOB_FEATURE_NAMES`; a model file lists the attributes it uses, and
classifies the extractor's full vector), so `train_from_renders` keeps that set.

The feature extractor uses a second shipped model (`default_adapted_classifier_path()`,
`data/ring_classifier_randomised.yml.gz`) for frames it segments with the colour model from
the decoded marker (another glove hue, light or camera: the configured glove colours no
longer fit), whose blobs look different, and for the hand found by its rings
(`FeatureConfig.ring_search`). It uses every attribute, including the light-free ones: the
blob's mean colour in linear light over the quiet zone's white (this frame's, else the
camera's last) against the ring's print colour, as a log ratio per channel split into
shading and chromatic error; the ring-coloured pixels beyond its hole in its grown box per
blob pixel (a ring is bounded by glove, a background stripe the glove's edge cuts goes on:
validation false positives median 2.1, rings 0.1); the share of its pixels in each colour
range; its rank and count among the blobs of its ring colour. Recipe (510 s at load 13
on the 2 cores): the default renders above (seed 101, 600 frames, with their
background-only frames) plus 96 randomised training scenes (1000..1095, sim/seeds.py, 10
frames each) with up to 48 blobs a frame and 48 background-only frames (default-scene
backgrounds, a fresh extractor), clutter subsampled to 6 x the mean finger count, no class
balancing, 60 trees of depth <= 11 (840 KB)::

    from common.hand_model import load_hand_model
    from services.camera_agent.ring_classifier import default_adapted_classifier_path
    from sim.training import train_adapted_from_renders
    train_adapted_from_renders(load_hand_model()).save(default_adapted_classifier_path())

i.e. `python -m sim.training --recipe adapted --out <path>`. Validation (the detector
evaluation's scorer on the same renders, 15 frames a scene; the shipped model before, of the
attributes before the light-free ones on 48 scenes x 20 frames, cut 0.4, in brackets):
2000-2009 ring recall 0.568 at precision 0.848 [0.532 / 0.827]; 2010-2029 0.601 / 0.816
[0.556 / 0.790]; 2030-2049 (used for no choice) 0.490 / 0.705 [0.459 / 0.701]. Without the
background-only frames 0.573 / 0.862 and 0.596 / 0.827, but a default-scene background frame
(tests/test_features.py) got a ring. The variants, all without them at cut 0.45: trained the
same way (depth 12) without the light-free attributes: 0.544 / 0.816 and
0.564 / 0.799 at the same cut; the light-free attributes without the two rank terms and the
range shares 0.544 / 0.854, 0.584 / 0.841; depth 12 (1.06 MB) or 100 trees of depth 16 no
better; clutter subsampled to 4 x or 8 x moves along the same curve (0.579 / 0.801, 0.549 /
0.891 on 2000-2009). The adapted model on every frame (also where the configured colours
fit) costs the default scene's precision (0.978 -> 0.963 with the model before), so the
default scene keeps the first model.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

N_CLASSES = 6
CLUTTER = 5
FORMAT = "handtrack-ring-classifier"
FORMAT_VERSION = 1
DEFAULT_MODEL_NAME = "ring_classifier.yml.gz"
ADAPTED_MODEL_NAME = "ring_classifier_randomised.yml.gz"


def default_adapted_classifier_path() -> Path:
    """The shipped model for frames segmented with the marker's colour model (randomised
    scenes: another glove, light or camera), `data/ring_classifier_randomised.yml.gz`."""
    return Path(str(resources.files("services.camera_agent") / "data" / ADAPTED_MODEL_NAME))


_ADAPTED_CACHE: dict[str, RingClassifier] = {}


def load_default_adapted() -> RingClassifier:
    """The shipped adapted model, read once per process."""
    if "model" not in _ADAPTED_CACHE:
        ref = resources.files("services.camera_agent") / "data" / ADAPTED_MODEL_NAME
        with resources.as_file(ref) as p:
            _ADAPTED_CACHE["model"] = RingClassifier.load(p)
    return _ADAPTED_CACHE["model"]


class ModelFileError(ValueError):
    """A classifier file that cannot be used; the message names the file and the reason."""


def default_classifier_path() -> Path:
    """The shipped model, inside the installed package (`services/camera_agent/data/`)."""
    return Path(str(resources.files("services.camera_agent") / "data" / DEFAULT_MODEL_NAME))


class RingClassifier:
    """Random forest over blob attribute vectors (`features.BLOB_FEATURE_NAMES`)."""

    def __init__(self, n_trees: int = 60, max_depth: int = 12, min_sample_count: int = 2,
                 feature_names: tuple[str, ...] | None = None):
        from services.camera_agent.features import BLOB_FEATURE_NAMES

        self.n_trees = int(n_trees)
        self.max_depth = int(max_depth)
        self.min_sample_count = int(min_sample_count)
        self.feature_names = tuple(feature_names or BLOB_FEATURE_NAMES)
        unknown = [n for n in self.feature_names if n not in BLOB_FEATURE_NAMES]
        if unknown:
            raise ValueError(f"feature_names: not blob attributes of this extractor: {unknown[:3]}")
        # a model may use a subset of the extractor's attributes: their columns in its vector
        self._columns = np.array([BLOB_FEATURE_NAMES.index(n) for n in self.feature_names], np.int64)
        self._n_all = len(BLOB_FEATURE_NAMES)
        self.model: cv2.ml.RTrees | None = None
        self.class_labels = np.arange(N_CLASSES)
        self.info: dict[str, str] = {}

    @property
    def n_features(self) -> int:
        return len(self.feature_names)

    def _select(self, X: np.ndarray) -> np.ndarray:
        """The model's columns of (N, D) attributes: D its own count, or the extractor's full
        vector (`features.BLOB_FEATURE_NAMES`)."""
        if X.ndim == 2 and X.shape[1] == self._n_all and self.n_features != self._n_all:
            return np.ascontiguousarray(X[:, self._columns])
        if X.ndim != 2 or X.shape[1] != self.n_features:
            raise ValueError(f"features: expected (N, {self.n_features}) or (N, {self._n_all}), "
                             f"got {X.shape}")
        return X

    @property
    def is_trained(self) -> bool:
        return self.model is not None and self.model.isTrained()

    # -- training and prediction
    def train(self, features: np.ndarray, labels: np.ndarray, balance: bool = True,
              rng_seed: int = 0) -> RingClassifier:
        """Fit on (N, D) float32 attributes (D: `feature_names`, or the full vector) and (N,)
        int labels in 0..5 (5 = clutter).
        `balance`: class priors inversely proportional to the class counts, so the many
        clutter blobs do not drown the rings. `rng_seed` seeds OpenCV's RNG (bootstrap
        samples, split variables), so training is reproducible."""
        X = self._select(np.ascontiguousarray(features, dtype=np.float32))
        y = np.ascontiguousarray(labels, dtype=np.int32).ravel()
        if y.shape != (X.shape[0],):
            raise ValueError(f"labels: expected ({X.shape[0]},), got {y.shape}")
        if y.size == 0 or y.min() < 0 or y.max() >= N_CLASSES:
            raise ValueError(f"labels: expected integers in 0..{N_CLASSES - 1}")
        if not np.all(np.isfinite(X)):
            raise ValueError("features: expected finite values")
        m = cv2.ml.RTrees_create()
        m.setMaxDepth(self.max_depth)
        m.setMinSampleCount(self.min_sample_count)
        m.setMaxCategories(N_CLASSES)
        m.setActiveVarCount(0)  # sqrt(D) per split
        m.setCalculateVarImportance(False)
        m.setTermCriteria((cv2.TERM_CRITERIA_MAX_ITER, self.n_trees, 0.0))
        if balance:
            counts = np.bincount(y, minlength=N_CLASSES).astype(np.float64)
            present = counts > 0
            pri = np.zeros(N_CLASSES)
            pri[present] = counts[present].sum() / (present.sum() * counts[present])
            m.setPriors(pri[present].astype(np.float32).reshape(-1, 1))
        td = cv2.ml.TrainData_create(X, cv2.ml.ROW_SAMPLE, y)
        cv2.setRNGSeed(int(rng_seed))
        m.train(td)
        self.model = m
        self.class_labels = np.unique(y)
        return self

    def predict_proba(self, features: np.ndarray) -> np.ndarray:
        """(N, D) -> (N, 6) class probabilities (fraction of tree votes); D: the model's
        attributes or the extractor's full vector."""
        if not self.is_trained:
            raise RuntimeError("RingClassifier: not trained (call train or load)")
        X = self._select(np.ascontiguousarray(features, dtype=np.float32))
        out = np.zeros((X.shape[0], N_CLASSES))
        if X.shape[0] == 0:
            return out
        votes = self.model.getVotes(X, 0)  # row 0: class labels, then one row per sample
        labels = votes[0].astype(np.int64)
        v = votes[1:].astype(np.float64)
        out[:, labels] = v
        total = out.sum(axis=1, keepdims=True)
        return out / np.maximum(total, 1.0)

    def predict(self, features: np.ndarray) -> np.ndarray:
        return np.argmax(self.predict_proba(features), axis=1)

    # -- files
    def save(self, path: str | Path) -> None:
        """Write the model as OpenCV FileStorage (YAML; gzip if the name ends in .gz)."""
        if not self.is_trained:
            raise RuntimeError("RingClassifier.save: not trained")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp" + "".join(path.suffixes[-2:]))
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        try:
            fs.write("format", FORMAT)
            fs.write("format_version", FORMAT_VERSION)
            fs.write("feature_names", ",".join(self.feature_names))
            fs.write("n_trees", self.n_trees)
            fs.write("max_depth", self.max_depth)
            fs.write("min_sample_count", self.min_sample_count)
            for k, v in self.info.items():
                fs.write(f"info_{k}", str(v))
            fs.startWriteStruct("model", cv2.FILE_NODE_MAP)
            self.model.write(fs)
            fs.endWriteStruct()
        finally:
            fs.release()
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | Path) -> RingClassifier:
        """Read a model written by `save`. Raises FileNotFoundError (missing file) or
        ModelFileError (unreadable, not a ring classifier, wrong attributes), naming the file."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"ring classifier model {str(path)!r}: no such file")

        def bad(why: str) -> ModelFileError:
            return ModelFileError(f"ring classifier model {str(path)!r}: {why}")

        with open(path, "rb") as fh:
            head = fh.read(16)
        if not head.startswith((b"%YAML", b"\x1f\x8b")) and not head.lstrip().startswith(b"<?xml"):
            raise bad("not an OpenCV FileStorage file (YAML, XML or gzip)")
        fs = None
        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
            if not fs.isOpened():
                raise bad("not a readable OpenCV FileStorage file")
            fmt = fs.getNode("format")
            if fmt.empty() or not fmt.isString() or fmt.string() != FORMAT:
                raise bad(f"not a {FORMAT} file (no 'format: {FORMAT}')")
            version = int(fs.getNode("format_version").real())
            if version != FORMAT_VERSION:
                raise bad(f"format_version {version}, this code reads {FORMAT_VERSION}")
            names = tuple(n for n in fs.getNode("feature_names").string().split(",") if n)
            from services.camera_agent.features import BLOB_FEATURE_NAMES

            unknown = [n for n in names if n not in BLOB_FEATURE_NAMES]
            if not names or unknown or len(set(names)) != len(names):
                raise bad(f"trained on blob attributes this extractor does not compute "
                          f"({', '.join(unknown[:3]) or 'none or repeated'}); retrain it")
            clf = cls(int(fs.getNode("n_trees").real()), int(fs.getNode("max_depth").real()),
                      int(fs.getNode("min_sample_count").real()), names)
            node = fs.getNode("model")
            if node.empty():
                raise bad("no 'model' node")
            m = cv2.ml.RTrees_create()
            m.read(node)
            if not m.isTrained() or m.getVarCount() != len(names):
                raise bad("corrupt model (untrained or wrong number of attributes)")
            votes = m.getVotes(np.zeros((1, len(names)), np.float32), 0)
            clf.model = m
            clf.class_labels = votes[0].astype(np.int64)
            if clf.class_labels.min() < 0 or clf.class_labels.max() >= N_CLASSES:
                raise bad(f"class labels {clf.class_labels.tolist()} outside 0..{N_CLASSES - 1}")
        except ModelFileError:
            raise
        except Exception as exc:  # cv2.error, or SystemError from the bindings on a broken file
            last = (str(exc).strip().splitlines() or [type(exc).__name__])[-1]
            raise bad(f"corrupt or unreadable ({last})") from None
        finally:
            if fs is not None:
                fs.release()
        return clf

    @classmethod
    def load_default(cls) -> RingClassifier:
        """The shipped model, also from a zipped install (`importlib.resources.as_file`)."""
        ref = resources.files("services.camera_agent") / "data" / DEFAULT_MODEL_NAME
        with resources.as_file(ref) as p:
            return cls.load(p)
