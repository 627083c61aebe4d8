"""The glove's colour model: an HSV histogram of glove pixels, learned from frames where the
glove is marked (user masks: white = glove; or the simulated glove's labels), and the HSV
ranges the feature extractor segments the glove with, derived from it.

File (JSON): {"kind": "handtrack.glove_colour", "version": 1, "bins": [h, s, v],
"histogram": [...] (glove pixel counts, h x s x v), "tight_hsv": [[lo], [hi]] (96% of the
glove pixels),
"coarse_hsv": [[lo], [hi]], "background_in_tight_range" / "background_in_coarse_range": share
of the frames' other pixels inside the range, "neutral": hue range too wide to mean anything,
"source": "..."}. Both ranges start from the glove pixels' percentiles and are then moved in off
the background (TIGHT_BACKGROUND_FRAC below).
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
# The percentile box takes in whatever the masks' rim holds (a glove's blend with a grey
# background has its hue and a low saturation): each bound then moves in, the one that drops
# the most background per glove pixel first, until the tight range takes in at most
# TIGHT_BACKGROUND_FRAC of the background, keeping TIGHT_MIN_MASS of the glove pixels. Measured
# on the sim glove's proposed masks (PNG frames, glove-frame seeds 11, 12): the percentile box's
# S >= 35 took in 1.8 % of the background, and with the shipped classifier ring recall on the
# tracking frames fell from 0.97 to 0.80 (the largest glove-coloured component was background);
# the shipped range takes in 0.4 %.
TIGHT_BACKGROUND_FRAC = 0.005
TIGHT_MIN_MASS = 0.85  # the shipped tight range holds 0.91 of the true glove pixels (tracking frames)
COARSE_BACKGROUND_FRAC = 0.03  # the shipped coarse range takes in 3.0-3.2 % (glove / tracking frames)
SHRINK_STEP_HSV = (1, 4, 4)  # bin widths of the shrink (hue 0..179, S and V 0..255)


def _hsv_pixels(image_bgr: np.ndarray, mask: np.ndarray) -> np.ndarray:
    hsv = cv2.cvtColor(cv2.blur(image_bgr, (3, 3)), cv2.COLOR_BGR2HSV)
    return hsv[mask.astype(bool)]


def _range(pixels: np.ndarray, mass: float) -> tuple[list[int], list[int]]:
    lo = np.percentile(pixels, 50 * (1 - mass), axis=0)
    hi = np.percentile(pixels, 100 - 50 * (1 - mass), axis=0)
    return [int(np.floor(x)) for x in lo], [int(np.ceil(x)) for x in hi]


def _box_counts(pixels: np.ndarray) -> np.ndarray:
    """3-D prefix sums of the pixels' counts on the SHRINK_STEP_HSV grid, zero-padded in front."""
    step = np.array(SHRINK_STEP_HSV)
    shape = (180 // step[0], 256 // step[1], 256 // step[2])
    idx = np.minimum(pixels.astype(np.int64) // step, np.array(shape) - 1)
    flat = np.ravel_multi_index(idx.T, shape) if len(idx) else np.zeros(0, np.int64)
    h = np.bincount(flat, minlength=int(np.prod(shape))).reshape(shape)
    cum = np.zeros(tuple(n + 1 for n in shape), np.int64)
    cum[1:, 1:, 1:] = h.cumsum(0).cumsum(1).cumsum(2)
    return cum


def _in_box(cum: np.ndarray, lo, hi) -> int:
    """Pixels in the bins lo..hi (inclusive, per channel) from the prefix sums."""
    (a0, a1, a2), (b0, b1, b2) = lo, (hi[0] + 1, hi[1] + 1, hi[2] + 1)
    return int(cum[b0, b1, b2] - cum[a0, b1, b2] - cum[b0, a1, b2] - cum[b0, b1, a2]
               + cum[a0, a1, b2] + cum[a0, b1, a2] + cum[b0, a1, a2] - cum[a0, a1, a2])


def _shrink_from_background(g_cum: np.ndarray, b_cum: np.ndarray, box: tuple[list[int], list[int]],
                            max_background: int, min_glove: int, inner=None) -> tuple[list[int], list[int]]:
    """The box (HSV values) moved in, bound by bound, the one that drops the most background per
    glove pixel first, until it holds at most `max_background` background pixels, keeping
    `min_glove` glove pixels and never crossing the `inner` box."""
    step = np.array(SHRINK_STEP_HSV)
    lo, hi = list(np.array(box[0]) // step), list(np.array(box[1]) // step)
    ilo, ihi = ((np.array(inner[0]) // step).tolist(), (np.array(inner[1]) // step).tolist()) if inner else (
        None, None)
    g_in, b_in = _in_box(g_cum, lo, hi), _in_box(b_cum, lo, hi)
    while b_in > max_background:
        best = None
        for c in range(3):
            for side in (0, 1):
                nlo, nhi = list(lo), list(hi)
                while True:  # to the first step that drops background (across empty bins)
                    if side == 0:
                        nlo[c] += 1
                    else:
                        nhi[c] -= 1
                    if nlo[c] > nhi[c] or (inner and (nlo[c] > ilo[c] or nhi[c] < ihi[c])):
                        g = None
                        break
                    g, b = _in_box(g_cum, nlo, nhi), _in_box(b_cum, nlo, nhi)
                    if g < min_glove or b < b_in:
                        break
                if g is None or g < min_glove:
                    continue
                score = (b_in - b) / (g_in - g + 1.0)  # background dropped per glove pixel lost
                if best is None or score > best[0]:
                    best = (score, nlo, nhi, g, b)
        if best is None:
            break
        _, lo, hi, g_in, b_in = best
    lo_v = [max(int(v), int(o)) for v, o in zip(np.array(lo) * step, box[0], strict=True)]
    hi_v = [min(int(v), int(o)) for v, o in zip((np.array(hi) + 1) * step - 1, box[1], strict=True)]
    return lo_v, hi_v


def learn_glove_colour(images: list[np.ndarray], masks: list[np.ndarray], source: str = "") -> dict:
    """The colour model from glove masks (uint8/bool, same size as the images)."""
    if not images or len(images) != len(masks):
        raise CalibrationError("need as many glove masks as images (at least one)")
    pixels = np.concatenate([_hsv_pixels(im, m) for im, m in zip(images, masks, strict=True)])
    if len(pixels) < 500:
        raise CalibrationError(f"only {len(pixels)} glove pixels in the masks: is the glove marked?")
    hist, _ = np.histogramdd(pixels.astype(float), bins=BINS, range=((0, 180), (0, 256), (0, 256)))
    # the rest of the frames (a near-neutral dark glove: hair, sleeves, monitors, shelves):
    # pixels further than BACKGROUND_GAP_PX from the glove, every other row and column
    background = []
    for im, m in zip(images, masks, strict=True):
        near = cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=BACKGROUND_GAP_PX)
        hsv = cv2.cvtColor(cv2.blur(im, (3, 3)), cv2.COLOR_BGR2HSV)
        background.append(hsv[::2, ::2][near[::2, ::2] == 0])
    background = np.concatenate(background)
    g_cum, b_cum, n_bg = _box_counts(pixels), _box_counts(background), len(background)
    tight = _range(pixels, TIGHT_MASS)
    (dlo, dhi), top = COARSE_MARGIN_HSV, (179, 255, 255)
    coarse = ([max(v - d, 0) for v, d in zip(tight[0], dlo, strict=True)],
              [min(v + d, t) for v, d, t in zip(tight[1], dhi, top, strict=True)])
    if n_bg:
        tight = _shrink_from_background(g_cum, b_cum, tight, TIGHT_BACKGROUND_FRAC * n_bg,
                                        TIGHT_MIN_MASS * len(pixels))
        coarse = _shrink_from_background(g_cum, b_cum, coarse, COARSE_BACKGROUND_FRAC * n_bg, 0, inner=tight)
    lo, hi = np.array(tight[0], np.uint8), np.array(tight[1], np.uint8)
    n_bg_in = int(np.all((background >= lo) & (background <= hi), axis=1).sum())
    clo, chi = np.array(coarse[0], np.uint8), np.array(coarse[1], np.uint8)
    n_bg_coarse = int(np.all((background >= clo) & (background <= chi), axis=1).sum())
    return {"kind": "handtrack.glove_colour", "version": 1, "bins": list(BINS),
            "histogram": hist.astype(int).ravel().tolist(), "tight_hsv": list(tight),
            "coarse_hsv": list(coarse), "pixels": int(len(pixels)),
            "background_in_tight_range": float(n_bg_in / n_bg) if n_bg else 0.0,
            "background_in_coarse_range": float(n_bg_coarse / n_bg) if n_bg else 0.0,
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
