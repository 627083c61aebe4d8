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
                              match_px: float = 4.0, progress: bool = True
                              ) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Blob attributes (N, D), labels (N,) (5 = clutter) and counts of matched / missed rings."""
    from tqdm import tqdm

    from services.camera_agent.features import FeatureExtractor
    from services.camera_agent.ring_classifier import CLUTTER

    folder = Path(folder)
    extractor = FeatureExtractor(hand, None)
    xs, ys = [], []
    stats = {"images": 0, "rings_labelled": 0, "rings_matched": 0, "clutter_blobs": 0}
    for name, rings in tqdm(sorted(labels.items()), desc="glove frames", unit="img", disable=not progress):
        path = folder / name
        if not path.exists():
            raise CalibrationError(f"labelled image {path} does not exist")
        _obs, dbg = extractor.extract(read_image(path), "calib", 0)
        stats["images"] += 1
        stats["rings_labelled"] += len(rings)
        if not len(dbg.blob_areas_px):
            continue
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
            stats["rings_matched"] += len(np.unique(nearest[hit]))
        stats["clutter_blobs"] += int(np.sum(keep & (y == CLUTTER)))
        xs.append(dbg.blob_features[keep])
        ys.append(y[keep])
    if not xs:
        raise CalibrationError("no candidate blobs in the labelled images: is the glove in view?")
    return np.concatenate(xs).astype(np.float32), np.concatenate(ys), stats
