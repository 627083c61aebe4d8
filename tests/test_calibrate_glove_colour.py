"""The glove colour model learned from masked frames segments the glove of another seed."""

from __future__ import annotations

import cv2
import numpy as np

from common.hand_model import load_hand_model
from services.calibrate import cli
from services.calibrate.glove_colour import feature_config_with, load_glove_colour, sim_glove_frames
from services.camera_agent.features import FeatureConfig, FeatureExtractor


def _glove_iou(extractor, images, masks) -> float:
    ious = []
    for image, truth in zip(images, masks, strict=True):
        _obs, dbg = extractor.extract(image, "cam0", 0)
        if dbg.roi0_xywh_px is None or dbg.glove_roi0 is None or truth.sum() < 200:
            continue
        x, y, w, h = dbg.roi0_xywh_px
        got = np.zeros(truth.shape, bool)
        got[y:y + h, x:x + w] = dbg.glove_roi0.astype(bool)
        ious.append((got & truth).sum() / max((got | truth).sum(), 1))
    assert len(ious) >= 10
    return float(np.median(ious))


def test_learned_glove_colour_from_masks_segments_another_seed(tmp_path, capsys):
    images, masks = sim_glove_frames(31, 20)
    (tmp_path / "img").mkdir()
    (tmp_path / "mask").mkdir()
    for k, (im, m) in enumerate(zip(images, masks, strict=True)):
        cv2.imwrite(str(tmp_path / "img" / f"f{k:03d}.png"), im)
        cv2.imwrite(str(tmp_path / "mask" / f"f{k:03d}.png"), m.astype(np.uint8) * 255)
    out = tmp_path / "glove.json"
    rc = cli.main(["glove-colour", "--images", str(tmp_path / "img"), "--masks", str(tmp_path / "mask"),
                   "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    model = load_glove_colour(out)
    assert sum(model["histogram"]) == model["pixels"] > 10_000
    hand = load_hand_model()
    test_images, test_masks = sim_glove_frames(77, 10)
    learned = _glove_iou(FeatureExtractor(hand, None, feature_config_with(FeatureConfig(), model)),
                         test_images, test_masks)
    default = _glove_iou(FeatureExtractor(hand, None), test_images, test_masks)
    print(f"glove IoU: learned {learned:.3f}, default {default:.3f}")
    assert learned >= 0.85 and learned >= default - 0.05, (learned, default)


def test_glove_colour_errors(tmp_path, capsys):
    (tmp_path / "img").mkdir()
    cv2.imwrite(str(tmp_path / "img" / "a.png"), np.zeros((8, 8, 3), np.uint8))
    rc = cli.main(["glove-colour", "--images", str(tmp_path / "img"), "--masks", str(tmp_path / "none"),
                   "--out", str(tmp_path / "g.json")])
    assert rc == 2 and "no glove mask" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text('{"kind": "other"}')
    try:
        load_glove_colour(bad)
    except ValueError as exc:
        assert "bad.json" in str(exc)
    else:
        raise AssertionError("a foreign file must be rejected")


def test_a_neutral_glove_is_flagged_and_its_background_share_measured():
    """A dark grey (near-neutral) glove: the learned range has no usable hue and takes in more
    of the background than the shipped bluish glove's; the model says both."""
    from services.calibrate.glove_colour import learn_glove_colour
    from sim.perturb import Perturbation, perturb

    images, masks = sim_glove_frames(31, 6)
    rng = np.random.default_rng(0)
    labels = [np.where(m, 1, 0).astype(np.int16) for m in masks]  # glove pixels get a glove label
    grey = [perturb(im, lab, Perturbation(glove="dark_grey"), rng)
            for im, lab in zip(images, labels, strict=True)]
    blue = learn_glove_colour(images, masks)
    neutral = learn_glove_colour(grey, masks)
    assert neutral["neutral"] and not blue["neutral"]
    assert neutral["background_in_tight_range"] > blue["background_in_tight_range"]
