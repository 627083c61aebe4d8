"""Ring-classifier training data from the renderer: every candidate blob of the real feature
extractor on rendered frames, labelled by the renderer's labels buffer (`sim.sequence.blob_truth`).

`python -m sim.training --seed 101 --frames 600 --out FILE` makes a model like the shipped
default one; `python -m sim.training --recipe adapted --out FILE` the shipped adapted one
(`train_adapted_from_renders`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from common.hand_model import HandModel
from common.rig import load_rig
from services.camera_agent.features import (
    BASE_BLOB_FEATURE_NAMES,
    BLOB_FEATURE_NAMES,
    FeatureConfig,
    FeatureExtractor,
)
from services.camera_agent.ring_classifier import CLUTTER, N_CLASSES, RingClassifier
from sim import render as R
from sim.seeds import TRAIN_SEEDS, require_split
from sim.sequence import blob_truth, default_rig_path, render_scenes, render_sequence

DEFAULT_SEED = 101  # the default scene's training sequence (the shipped model)
ADAPTED_FEATURES = BLOB_FEATURE_NAMES  # the adapted model's attributes: all of them


def train_from_renders(hand: HandModel, seed: int | None = None, n_frames: int = 600, rig=None,
                       config=None, n_backgrounds: int = 24, n_background_only: int | None = None,
                       progress: bool = False, scene: str = "default", n_scenes: int = 24,
                       **model_kwargs) -> RingClassifier:
    """Render the simulated glove (`GloveMotion(hand, seed)`, the detector-evaluation
    dolly between 0.3 and 0.7 m on every camera of `rig`, default the sim rig) over
    `n_backgrounds` seeded cluttered backgrounds, run the extractor without a classifier
    and label each candidate blob from the renderer's labels buffer (most pixels
    ring_label(f) -> f, else clutter); add the blobs of `n_background_only` frames with
    no hand (default n_frames / 10: fallback segments of dark clutter); train.

    `scene="randomised"`: `n_scenes` randomised scenes instead (seeds `seed`.. , default the
    first training seeds, `sim.seeds.TRAIN_SEEDS`; other seeds are refused)."""
    seed = (DEFAULT_SEED if scene == "default" else TRAIN_SEEDS.start) if seed is None else int(seed)
    X, y = training_data_from_renders(hand, seed, n_frames, rig, config, n_backgrounds, n_background_only,
                                      progress, scene=scene, n_scenes=n_scenes)
    model_kwargs.setdefault("feature_names", BASE_BLOB_FEATURE_NAMES)  # the shipped default model's
    clf = RingClassifier(**model_kwargs)
    clf.train(X, y, rng_seed=seed)
    counts = np.bincount(y, minlength=N_CLASSES)
    clf.info = {"seed": str(seed), "n_frames": str(n_frames), "n_backgrounds": str(n_backgrounds),
                "class_counts": ",".join(str(int(c)) for c in counts)}
    return clf


def train_adapted_from_renders(hand: HandModel, seed: int | None = None, n_scenes: int = 96,
                               frames_per_scene: int = 10, clutter_per_finger: float = 6.0,
                               n_background_only: int = 48,
                               features: tuple[str, ...] = ADAPTED_FEATURES, progress: bool = False,
                               n_trees: int = 60, max_depth: int = 11) -> RingClassifier:
    """The adapted model (`ring_classifier.default_adapted_classifier_path`): the default
    scene's training data (seed `DEFAULT_SEED`, 600 frames) plus `n_scenes` randomised
    training scenes from `seed` (default the first training seed) of `frames_per_scene`
    frames each, with up to 48 blobs a frame, and `n_background_only` frames without a hand
    (the default scene's backgrounds, a fresh extractor); clutter subsampled to
    `clutter_per_finger` x the mean finger count, no class balancing."""
    seed = TRAIN_SEEDS.start if seed is None else int(seed)
    Xd, yd = training_data_from_renders(hand, DEFAULT_SEED, 600, progress=progress)
    cfg = FeatureConfig(max_blobs=48)
    Xr, yr = training_data_from_renders(hand, seed, n_scenes * frames_per_scene, config=cfg,
                                        scene="randomised", n_scenes=n_scenes,
                                        n_background_only=n_background_only, progress=progress,
                                        fresh_background=True)
    X, y = np.concatenate([Xd, Xr]), np.concatenate([yd, yr])
    clutter = np.flatnonzero(y == CLUTTER)
    n_keep = min(len(clutter), int(clutter_per_finger * np.bincount(y, minlength=N_CLASSES)[:CLUTTER].mean()))
    rng = np.random.default_rng(DEFAULT_SEED)
    keep = np.sort(np.concatenate([np.flatnonzero(y != CLUTTER), rng.choice(clutter, n_keep, replace=False)]))
    clf = RingClassifier(n_trees=n_trees, max_depth=max_depth, feature_names=features)
    clf.train(X[keep], y[keep], balance=False, rng_seed=DEFAULT_SEED)
    counts = np.bincount(y[keep], minlength=N_CLASSES)
    clf.info = {"recipe": "adapted", "seed": str(seed), "n_scenes": str(n_scenes),
                "frames_per_scene": str(frames_per_scene),
                "class_counts": ",".join(str(int(c)) for c in counts)}
    return clf


def training_data_from_renders(hand: HandModel, seed: int, n_frames: int, rig=None, config=None,
                               n_backgrounds: int = 24, n_background_only: int | None = None,
                               progress: bool = False, scene: str = "default",
                               n_scenes: int = 24, fresh_background: bool = False
                               ) -> tuple[np.ndarray, np.ndarray]:
    """(N, D) blob attributes and (N,) labels for `train_from_renders`. `fresh_background`:
    the background-only frames go through a new extractor of `hand` (not the last scene's,
    with its held place and colour model)."""
    rig = rig or load_rig(default_rig_path())
    ex = FeatureExtractor(hand, None, config)
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    if scene == "randomised":
        n_scenes = max(1, min(int(n_scenes), n_frames))
        seeds = range(int(seed), int(seed) + n_scenes)
        require_split(seeds, "train", "ring-classifier training")
        seq = render_scenes(hand, seeds, max(1, n_frames // n_scenes), rig)
        total = max(1, n_frames // n_scenes) * n_scenes * len(rig.cameras)
    else:
        seq = render_sequence(hand, seed, n_frames, rig, n_backgrounds=n_backgrounds)
        total = n_frames * len(rig.cameras)
    if progress:
        from tqdm import tqdm

        seq = tqdm(seq, total=total, desc="ring classifier data", unit="img", leave=False)
    for ef in seq:
        if ef.hand is not None and ef.hand is not ex.hand:  # a randomised scene's own hand
            ex = FeatureExtractor(ef.hand, None, config)
        _obs, dbg = ex.extract(ef.render.image_bgr, ef.cam.cam_id, ef.t_ns)
        if len(dbg.blob_areas_px):
            xs.append(dbg.blob_features)
            ys.append(blob_truth(dbg, ef.render.labels))
    n_bg = n_frames // 10 if n_background_only is None else n_background_only
    cam = next(iter(rig.cameras.values()))
    if fresh_background:
        ex = FeatureExtractor(hand, None, config)
    for j in range(n_bg):
        bg = R.make_background(cam.width_px, cam.height_px, [int(seed), 0xB6, j])
        img = R._add_noise(bg, 2.0, np.random.default_rng([seed, j]))  # the renderer's sensor noise
        _obs, dbg = ex.extract(img, cam.cam_id, 0)
        if len(dbg.blob_areas_px):
            xs.append(dbg.blob_features)
            ys.append(np.full(len(dbg.blob_areas_px), CLUTTER, np.int32))
    if not xs:
        raise RuntimeError("no candidate blobs in the rendered frames")
    return np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.int32)


def main(argv: list[str] | None = None) -> int:
    import argparse
    import time

    from common.hand_model import load_hand_model

    p = argparse.ArgumentParser(description="Train the fingertip-ring classifier on rendered frames")
    p.add_argument("--seed", type=int, default=None,
                   help=f"default scene: motion seed ({DEFAULT_SEED}); randomised: the first scene seed "
                        f"(default {TRAIN_SEEDS.start}; training seeds only, sim/seeds.py)")
    p.add_argument("--scene", choices=["default", "randomised"], default="default")
    p.add_argument("--scenes", type=int, default=None,
                   help="randomised: number of scenes (24; adapted recipe: 96)")
    p.add_argument("--frames", type=int, default=None,
                   help="frames in all (600; adapted recipe: frames per scene, 10)")
    p.add_argument("--recipe", choices=["default", "adapted"], default="default",
                   help="default: the default-scene model from --scene/--seed/--frames; adapted: the "
                        "shipped adapted model's recipe (default scene + --scenes randomised scenes, "
                        "default 96; ~10 min)")
    p.add_argument("--out", type=Path, required=True,
                   help="model file (the shipped one: services/camera_agent/data/ring_classifier.yml.gz)")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    if args.recipe == "adapted":
        clf = train_adapted_from_renders(load_hand_model(), seed=args.seed, n_scenes=args.scenes or 96,
                                         frames_per_scene=args.frames or 10, progress=True)
    else:
        clf = train_from_renders(load_hand_model(), seed=args.seed, n_frames=args.frames or 600,
                                 progress=True, scene=args.scene, n_scenes=args.scenes or 24)
    out = args.out
    clf.save(out)
    print(f"trained in {time.perf_counter() - t0:.0f} s on classes {clf.info['class_counts']}; wrote {out} "
          f"({math.ceil(out.stat().st_size / 1024)} KiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
