"""Training inputs from your own frames (`handtrack-calibrate label`): proposals to review.

For every frame where a palm marker is found, the feature extractor with the current models
(ring classifier, glove colour) proposes
- the glove mask: the closed hand segment without the candidate blobs (rings, clutter) and
  the palm markers, eroded by a pixel, written as `masks/<frame>.png` (white = glove), the
  input of `glove-colour --masks`;
- the rings: per finger the candidate blob the classifier gives that finger with the highest
  probability (at least `min_prob`), written to `labels.json` in the format of
  `glove --labels` (`{"frame.png": [[x_px, y_px, finger 0..4], ...]}`, blob centroids);
- a review picture `review/<frame>.png`: the mask outlined, every proposed ring circled with
  its finger's initial.
Frames without a palm marker get nothing (the hand region is not known there). Review the
pictures, delete a wrong ring's entry or fix its finger in `labels.json`, delete a wrong
mask; then train. With a glove unlike the simulated one, run it twice: once to learn the
colour (`glove-colour`), then again with `--glove-colour` so the segmentation fits.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from common.hand_model import FINGERS
from services.calibrate.board import CalibrationError
from services.calibrate.intrinsics import list_images, read_image

MIN_PROB = 0.5  # a ring proposal needs the classifier's majority vote for its finger
# Colour inliers of the hand segment. Measured on 80 sim frames (seed 202): without the cut the
# mask's precision is 0.95 (median; 0.45 worst) and the learned V range 18..165 against 29..70
# from the true masks.
COLOUR_MADS = 3.0


@dataclass
class Proposal:
    marker_ids: list[int]
    rings: list[list[float]]  # [x_px, y_px, finger]
    mask: np.ndarray | None  # (H, W) bool glove fabric


@dataclass
class LabelStats:
    frames: int = 0
    with_marker: int = 0
    rings: int = 0
    per_finger: list[int] = field(default_factory=lambda: [0] * len(FINGERS))


def propose(image_bgr: np.ndarray, extractor, min_prob: float = MIN_PROB) -> Proposal:
    obs, dbg = extractor.extract(image_bgr, "label", 0)
    if not obs.markers or dbg.roi0_xywh_px is None or dbg.hand_region_roi0 is None:
        return Proposal(sorted(obs.markers), [], None)
    H, W = image_bgr.shape[:2]
    x0, y0, w, h = dbg.roi0_xywh_px
    region = dbg.hand_region_roi0.astype(bool)
    if dbg.blob_labels_roi0 is not None:
        blobs = cv2.dilate((dbg.blob_labels_roi0 > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        region &= ~blobs
    mask = np.zeros((H, W), bool)
    mask[y0:y0 + h, x0:x0 + w] = region
    quads = np.zeros((H, W), np.uint8)
    for c in obs.markers.values():  # the marker and its white quiet zone are not glove
        centre = c.mean(axis=0)
        cv2.fillConvexPoly(quads, np.round(centre + 1.6 * (c - centre)).astype(np.int32), 1)
    mask &= quads == 0
    mask = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    mask &= _colour_inliers(image_bgr, mask)
    rings: list[list[float]] = []
    proba = np.asarray(dbg.blob_proba)
    if len(proba):
        best = np.argmax(proba, axis=1)
        for f in range(len(FINGERS)):
            cand = np.flatnonzero((best == f) & (proba[:, f] >= min_prob))
            if len(cand):
                j = cand[np.argmax(proba[cand, f])]
                x, y = dbg.blob_centroids_px[j]
                rings.append([round(float(x), 2), round(float(y), 2), f])
    return Proposal(sorted(obs.markers), rings, mask)


def _colour_inliers(image_bgr: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Pixels whose HSV lies within COLOUR_MADS robust deviations of the masked region's median:
    the hand segment's rim takes in background the colour model must not learn."""
    hsv = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2HSV).astype(np.float32)
    px = hsv[mask]
    if len(px) < 50:
        return mask
    med = np.median(px, axis=0)
    mad = np.maximum(np.median(np.abs(px - med), axis=0) * 1.4826, (2.0, 4.0, 4.0))
    return np.all(np.abs(hsv - med) <= COLOUR_MADS * mad, axis=-1)


def review_picture(image_bgr: np.ndarray, p: Proposal) -> np.ndarray:
    out = image_bgr.copy()
    if p.mask is not None:
        contours, _ = cv2.findContours(p.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, (0, 255, 255), 1)
    for x, y, f in p.rings:
        c = (int(round(x)), int(round(y)))
        cv2.circle(out, c, 9, (255, 255, 255), 1, cv2.LINE_AA)
        cv2.putText(out, FINGERS[int(f)][0].upper(), (c[0] + 10, c[1] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return out


def label_folder(images_dir: Path, out_dir: Path, extractor, min_prob: float = MIN_PROB,
                 progress: bool = True) -> LabelStats:
    from tqdm import tqdm

    paths = list_images(images_dir)
    for sub in ("masks", "review"):  # a rerun replaces the proposals of the last one
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
        for old in (out_dir / sub).iterdir():
            if old.is_file() and old.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"):
                old.unlink()
    labels: dict[str, list[list[float]]] = {}
    stats = LabelStats()
    for path in tqdm(paths, desc="propose labels", unit="img", disable=not progress):
        image = read_image(path)
        p = propose(image, extractor, min_prob)
        stats.frames += 1
        if p.mask is None:
            continue
        stats.with_marker += 1
        labels[path.name] = p.rings
        stats.rings += len(p.rings)
        for _x, _y, f in p.rings:
            stats.per_finger[int(f)] += 1
        cv2.imwrite(str(out_dir / "masks" / path.name), p.mask.astype(np.uint8) * 255)
        cv2.imwrite(str(out_dir / "review" / f"{path.stem}.png"), review_picture(image, p))
    if not labels:
        raise CalibrationError(f"no palm marker found in any of the {stats.frames} frames of {images_dir}: "
                               "keep the marker in view (print it with `handtrack-calibrate print markers`)")
    (out_dir / "labels.json").write_text(json.dumps(labels, indent=1))
    return stats
