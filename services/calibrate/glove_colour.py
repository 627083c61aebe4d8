"""The glove's colour model: an HSV histogram of glove pixels, learned from frames where the
glove is marked (user masks: white = glove; or the simulated glove's labels), and the HSV
ranges the feature extractor segments the glove with, derived from it.

File (JSON): {"kind": "handtrack.glove_colour", "version": 1, "bins": [h, s, v],
"histogram": [...] (glove pixel counts, h x s x v), "tight_hsv": [[lo], [hi]] (96% of the
glove pixels),
"coarse_hsv": [[lo], [hi]], "background_in_tight_range": share of the frames' other pixels
inside the tight range, "neutral": hue range too wide to mean anything, "source": "..."}.
`camera-agent --glove-colour FILE` and `handtrack-calibrate glove --glove-colour FILE` load it.

A near-neutral dark glove (black) has no hue: its range takes in hair, sleeves, monitors and
shelves. The camera agent does not trust the segment alone: the hand is the component of the
closed segment that holds a decoded palm marker, no further from it than the hand's reach,
and where the configured range no longer fits the palm band around the marker, that frame's
white balance and glove range come from the marker (`FeatureExtractor._marker_colour_model`).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from services.calibrate.board import CalibrationError

BINS = (30, 32, 32)  # OpenCV HSV: H in 0..179, S and V in 0..255
TIGHT_MASS = 0.96  # share of glove pixels inside the tight range
# The coarse range (grown into from the tight one) widens it as the shipped defaults do; the
# extreme percentiles would admit the glove's blend with the background (measured: IoU 0.22).
COARSE_MARGIN_HSV = (14, 22, 4), (14, 36, 5)
BACKGROUND_GAP_PX = 6  # background pixels for `background_in_tight_range`: this far from the glove
NEUTRAL_HUE_SPAN = 60  # tight hue range wider than this (of 180): a near-neutral glove
# `background_in_tight_range` above this: the colour alone does not separate the glove
BACKGROUND_WARN_FRAC = 0.02


def _hsv_pixels(image_bgr: np.ndarray, mask: np.ndarray) -> np.ndarray:
    hsv = cv2.cvtColor(cv2.blur(image_bgr, (3, 3)), cv2.COLOR_BGR2HSV)
    return hsv[mask.astype(bool)]


def _range(pixels: np.ndarray, mass: float) -> tuple[list[int], list[int]]:
    lo = np.percentile(pixels, 50 * (1 - mass), axis=0)
    hi = np.percentile(pixels, 100 - 50 * (1 - mass), axis=0)
    return [int(np.floor(x)) for x in lo], [int(np.ceil(x)) for x in hi]


def learn_glove_colour(images: list[np.ndarray], masks: list[np.ndarray], source: str = "") -> dict:
    """The colour model from glove masks (uint8/bool, same size as the images)."""
    if not images or len(images) != len(masks):
        raise CalibrationError("need as many glove masks as images (at least one)")
    pixels = np.concatenate([_hsv_pixels(im, m) for im, m in zip(images, masks, strict=True)])
    if len(pixels) < 500:
        raise CalibrationError(f"only {len(pixels)} glove pixels in the masks: is the glove marked?")
    hist, _ = np.histogramdd(pixels.astype(float), bins=BINS, range=((0, 180), (0, 256), (0, 256)))
    tight = _range(pixels, TIGHT_MASS)
    (dlo, dhi), top = COARSE_MARGIN_HSV, (179, 255, 255)
    coarse = ([max(v - d, 0) for v, d in zip(tight[0], dlo, strict=True)],
              [min(v + d, t) for v, d, t in zip(tight[1], dhi, top, strict=True)])
    # how much of the rest of the frames the tight range takes in (a near-neutral dark glove:
    # hair, sleeves, monitors, shelves): pixels further than BACKGROUND_GAP_PX from the glove
    lo, hi = np.array(tight[0], np.uint8), np.array(tight[1], np.uint8)
    n_bg = n_bg_in = 0
    for im, m in zip(images, masks, strict=True):
        near = cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=BACKGROUND_GAP_PX)
        inr = cv2.inRange(cv2.cvtColor(cv2.blur(im, (3, 3)), cv2.COLOR_BGR2HSV), lo, hi) > 0
        bg = near == 0
        n_bg += int(bg.sum())
        n_bg_in += int((inr & bg).sum())
    return {"kind": "handtrack.glove_colour", "version": 1, "bins": list(BINS),
            "histogram": hist.astype(int).ravel().tolist(), "tight_hsv": list(tight),
            "coarse_hsv": list(coarse), "pixels": int(len(pixels)),
            "background_in_tight_range": float(n_bg_in / n_bg) if n_bg else 0.0,
            "neutral": bool(tight[1][0] - tight[0][0] > NEUTRAL_HUE_SPAN), "source": source}


def save_glove_colour(model: dict, path: str | Path) -> None:
    Path(path).write_text(json.dumps(model))


def load_glove_colour(path: str | Path) -> dict:
    try:
        data = json.loads(Path(path).read_text())
        if not isinstance(data, dict) or data.get("kind") != "handtrack.glove_colour":
            raise ValueError("not a handtrack glove colour file")
        for key in ("tight_hsv", "coarse_hsv"):
            lo, hi = np.asarray(data[key], int)
            if lo.shape != (3,) or np.any(lo > hi):
                raise ValueError(f"{key}: expected [[h, s, v], [h, s, v]] with lo <= hi")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: cannot read the glove colour model ({exc})") from None
    return data


def feature_config_with(config, model: dict):
    """A FeatureConfig whose glove ranges come from the colour model."""
    (tlo, thi), (clo, chi) = model["tight_hsv"], model["coarse_hsv"]
    return replace(config, glove_hsv_lo=tuple(tlo), glove_hsv_hi=tuple(thi),
                   glove_coarse_hsv_lo=tuple(clo), glove_coarse_hsv_hi=tuple(chi))


def sim_glove_frames(seed: int, n_frames: int):
    """Rendered frames of the simulated glove and their glove masks (the labels buffer)."""
    from common.hand_model import load_hand_model
    from common.rig import default_sim_rig_path, load_rig
    from sim.sequence import render_sequence

    hand = load_hand_model()
    rig = load_rig(default_sim_rig_path())
    images, masks = [], []
    for ef in render_sequence(hand, seed, n_frames, rig, n_backgrounds=8):
        images.append(ef.render.image_bgr)
        masks.append(ef.render.glove_mask)
    return images, masks
