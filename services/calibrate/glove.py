"""Ring-classifier training from real frames with ring positions given by the user.

The labels file is JSON: `{"<image file name>": [[x_px, y_px, finger], ...], ...}` with
finger 0 thumb .. 4 little, one entry per ring visible in that image. The feature extractor
finds the candidate blobs of every image (without a classifier); a blob within
`match_px` of a labelled ring takes that finger, blobs farther than three times that from
every label are clutter, and the blobs in between are left out.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from common.hand_model import HandModel
from services.calibrate.board import CalibrationError
from services.calibrate.intrinsics import read_image

_AMBIGUOUS_FACTOR = 3.0
HOLDOUT_EVERY = 5  # every 5th labelled frame is held out to check a model trained on the others
# A finger whose held-out rings the model keeps and names right under this share: the model does
# not know that finger (too few or wrong labels). A gross-failure gate: on the simulator the
# held-out recall was 0.76-1.00 per finger (three sets of 200 glove frames).
MIN_HOLDOUT_RECALL = 0.5
MIN_HOLDOUT_RINGS = 10  # a finger with fewer held-out rings is reported, not judged


def read_ring_labels(path: str | Path) -> dict[str, np.ndarray]:
    """{image name: (n, 3) [x_px, y_px, finger]}; a malformed file names the entry at fault."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read ring labels ({exc})") from None
    if not isinstance(data, dict) or not data:
        raise CalibrationError(f"{path}: expected an object {{image name: [[x_px, y_px, finger], ...]}}")
    out = {}
    for name, rows in data.items():
        arr = np.asarray(rows, dtype=float).reshape(-1, 3) if rows else np.zeros((0, 3))
        if arr.ndim != 2 or arr.shape[1] != 3 or np.any((arr[:, 2] < 0) | (arr[:, 2] > 4)):
            raise CalibrationError(f"{path}: {name!r}: expected [[x_px, y_px, finger 0..4], ...]")
        out[name] = arr
    return out


def training_data_from_labels(hand: HandModel, folder: str | Path, labels: dict[str, np.ndarray],
                              match_px: float = 4.0, progress: bool = True, config=None, groups=None
                              ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Blob attributes (N, D), labels (N,) (5 = clutter) and counts of matched / missed rings;
    `groups` (a list), if given, gets each sample's frame number (for `holdout_check`).

    `config`: the FeatureConfig to find candidates with (e.g. `glove_colour.feature_config_with`
    the glove's colour model). The counts say, for every labelled ring without a candidate
    blob within `match_px`, the likely cause (`missed_by_cause`):
    - `no_hand`: no glove segment in that image (no palm marker decoded and no glove-coloured
      region: the glove's colour model does not fit, or the glove is out of view);
    - `outside_search_box`: the label is outside the box searched around the hand;
    - `label_in_glove_segment`: the labelled pixel was taken as glove (the glove's colour
      range swallows that ring's colour);
    - `not_ring_coloured`: the labelled pixel is in no ring colour range of the hand model
      (other ring colours, or the label is off the ring);
    - `blob_further_than_match_px`: a candidate blob within 3 x match_px (labels offset or
      a ring split into parts: raise --match-px);
    - `no_blob`: anything else (ring not a hole of the closed glove segment)."""
    import cv2
    from tqdm import tqdm

    from services.camera_agent.features import FeatureExtractor
    from services.camera_agent.ring_classifier import CLUTTER

    folder = Path(folder)
    extractor = FeatureExtractor(hand, None, config)
    xs, ys = [], []
    causes = {k: 0 for k in ("no_hand", "outside_search_box", "label_in_glove_segment", "not_ring_coloured",
                             "blob_further_than_match_px", "no_blob")}
    stats = {"images": 0, "rings_labelled": 0, "rings_matched": 0, "clutter_blobs": 0,
             "images_with_marker": 0, "missed_by_cause": causes}
    for name, rings in tqdm(sorted(labels.items()), desc="glove frames", unit="img", disable=not progress):
        path = folder / name
        if not path.exists():
            raise CalibrationError(f"labelled image {path} does not exist")
        image = read_image(path)
        _obs, dbg = extractor.extract(image, "calib", 0)
        stats["images"] += 1
        stats["rings_labelled"] += len(rings)
        stats["images_with_marker"] += int(dbg.marker_source == "marker")
        matched = np.zeros(len(rings), bool)
        d_label = np.full(len(rings), np.inf)
        if len(dbg.blob_areas_px):
            y = np.full(len(dbg.blob_areas_px), CLUTTER, np.int32)
            keep = np.ones(len(y), dtype=bool)
            if len(rings):
                d = np.linalg.norm(dbg.blob_centroids_px[:, None, :] - rings[None, :, :2], axis=-1)  # (b, r)
                nearest = np.argmin(d, axis=1)
                d_min = d[np.arange(len(d)), nearest]
                hit = d_min <= match_px
                y[hit] = rings[nearest[hit], 2].astype(np.int32)
                # Near a label but not on it (a part of a ring, a ring's neighbour): neither that
                # finger nor certainly clutter, so not a training sample.
                keep = hit | (d_min > _AMBIGUOUS_FACTOR * match_px)
                matched[np.unique(nearest[hit])] = True
                d_label = d.min(axis=0)
            stats["clutter_blobs"] += int(np.sum(keep & (y == CLUTTER)))
            xs.append(dbg.blob_features[keep])
            ys.append(y[keep])
            if groups is not None:
                groups.extend([stats["images"] - 1] * int(keep.sum()))
        stats["rings_matched"] += int(matched.sum())
        for r in np.flatnonzero(~matched):
            causes[_miss_cause(extractor, image, dbg, rings[r, :2], d_label[r], match_px, cv2)] += 1
    if not xs:
        raise CalibrationError(f"no candidate blobs in the labelled images: is the glove in view? "
                               f"({describe_misses(stats)})")
    return np.concatenate(xs).astype(np.float32), np.concatenate(ys), stats


def holdout_check(X: np.ndarray, y: np.ndarray, groups: np.ndarray, clutter_max_prob: float = 0.5,
                  every: int = HOLDOUT_EVERY) -> dict:
    """Train on all frames but every `every`-th, classify the held-out frames' blobs as the agent
    does (dropped when P(clutter) > `clutter_max_prob`, else the most likely finger): per finger
    the share of its held-out rings kept and named right (`recall`, None without any), and the
    share of held-out clutter kept as a ring (`clutter_kept`); `rings`: held-out rings per finger."""
    from services.camera_agent.ring_classifier import CLUTTER, RingClassifier

    held = (np.asarray(groups) % every) == every - 1
    out = {"held_out_frames": int(len(np.unique(np.asarray(groups)[held]))), "recall": [None] * CLUTTER,
           "rings": [int(np.sum(y[held] == f)) for f in range(CLUTTER)], "clutter_kept": None}
    if not held.any() or held.all():
        return out
    proba = RingClassifier().train(X[~held], y[~held]).predict_proba(X[held])
    kept = proba[:, CLUTTER] <= clutter_max_prob
    named = np.argmax(proba[:, :CLUTTER], axis=1)
    yh = y[held]
    for f in range(CLUTTER):
        sel = yh == f
        if sel.any():
            out["recall"][f] = round(float(np.mean(kept[sel] & (named[sel] == f))), 3)
    if (yh == CLUTTER).any():
        out["clutter_kept"] = round(float(np.mean(kept[yh == CLUTTER])), 3)
    return out


def _miss_cause(extractor, image: np.ndarray, dbg, xy: np.ndarray, d_blob: float, match_px: float,
                cv2) -> str:
    if dbg.roi0_xywh_px is None or dbg.glove_roi0 is None:
        return "no_hand"
    x0, y0, w, h = dbg.roi0_xywh_px
    u, v = int(round(xy[0])) - x0, int(round(xy[1])) - y0
    if not (0 <= u < w and 0 <= v < h):
        return "outside_search_box"
    if d_blob <= _AMBIGUOUS_FACTOR * match_px:
        return "blob_further_than_match_px"
    if dbg.glove_roi0[v, u]:
        return "label_in_glove_segment"
    px = image[y0 + v:y0 + v + 1, x0 + u:x0 + u + 1]
    if not extractor._ring_like(cv2.cvtColor(px, cv2.COLOR_BGR2HSV))[0, 0]:
        return "not_ring_coloured"
    return "no_blob"


_ADVICE = {
    "no_hand": "the glove was not found: make its colour model with `handtrack-calibrate glove-colour` "
               "and pass it with --glove-colour, and keep a palm marker in view",
    "outside_search_box": "labels far from the hand: are the labels for these images (x, y in pixels)?",
    "label_in_glove_segment": "the glove colour range takes in ring pixels: relearn the glove colour "
                              "(glove-colour) from tighter masks",
    "not_ring_coloured": "the labelled pixels are not the hand model's ring colours: check "
                         "ring_color_rgb in the hand file (--hand) and that labels sit on the rings",
    "blob_further_than_match_px": "candidate blobs lie near but not on the labels: raise --match-px",
    "no_blob": "the rings are not holes of the glove segment (glove colour model or lighting)",
}


def describe_misses(stats: dict) -> str:
    """One line: how many labelled rings had no candidate, by likely cause, and what to do."""
    causes = stats.get("missed_by_cause", {})
    missed = stats["rings_labelled"] - stats["rings_matched"]
    parts = [f"{n} {k}" for k, n in sorted(causes.items(), key=lambda kv: -kv[1]) if n]
    top = max(causes, key=causes.get) if causes and max(causes.values()) else None
    advice = f"; most likely: {_ADVICE[top]}" if top else ""
    return (f"{missed} of {stats['rings_labelled']} labelled rings had no candidate blob"
            f" ({', '.join(parts) or 'none'}){advice}")
