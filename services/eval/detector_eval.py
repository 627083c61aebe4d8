"""Score the feature extractor against the renderer's ground truth (paper III-B-1).

The evaluation sequence: the simulated glove (`GloveMotion(hand, seed)`, frames every
`FRAME_STEP_NS`) seen by the sim rig's cameras, each camera DOLLIED along its optical
axis so that its distance to the workspace centre follows `eval_distance_m` between 0.3
and 0.7 m (a cosine per camera, cameras out of phase). Moving the cameras rather than the
hand keeps the glove's own motion (postures, turns, tilts, sway) exactly the library
motion, and lets both cameras see the hand close up in turn (moving the hand towards one
camera would move it away from the other). At the rig's own 0.67 m a 30 mm palm marker is
~27 px; the dolly brings it above 40 px for about a third of the frames, where the
corner-accuracy bar applies.

Scores (`evaluate_detector`):
- `corner_rms_px`: RMS of the corner errors (px) of detected markers whose true side is
  >= `CORNER_BAR_MIN_SIDE_PX`; `corner_rms_px_all` over every detected visible marker.
- `marker_detection_rate`: detected / visible (renderer's `marker_visible`).
- `ring_recall`: visible rings (>= `RING_MIN_VISIBLE_PX` labelled pixels) with a detection
  on them / visible rings. A detection is "on ring f" when most of its blob's pixels carry
  `ring_label(f)` in the renderer's labels buffer (the same rule labels the training data).
- `ring_precision`: detections on a ring / detections.
- `ring_class_accuracy`: detections on ring f whose most probable class is f / detections
  on a ring.
- `hand_mask_iou_median` (hand mask vs the rendered hand) and
  `silhouette_edge_recall_median` (true silhouette pixels with a Canny edge within 1 px):
  the evidence maps of the observation model.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from common.hand_model import N_FINGERS, HandModel, load_hand_model
from common.rig import load_rig
from sim.sequence import (
    EVAL_DISTANCE_RANGE_M,
    blob_truth,
    default_rig_path,
    render_sequence,
)

CORNER_BAR_MIN_SIDE_PX = 40.0
RING_MIN_VISIBLE_PX = 8


def _progress(iterable, total: int, enabled: bool, desc: str):
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, unit="img", leave=False)


def _evidence_scores(obs, truth_mask: np.ndarray) -> tuple[float, float]:
    """IoU of the hand mask with the rendered hand (whole image), and the fraction of the
    true silhouette's pixels with a Canny edge within 1 px (inside the ROI)."""
    import cv2

    x, y, w, h = obs.roi_xywh_px
    full = np.zeros(truth_mask.shape, bool)
    full[y:y + h, x:x + w] = obs.hand_mask > 0
    iou = float(np.count_nonzero(full & truth_mask) / max(np.count_nonzero(full | truth_mask), 1))
    t = truth_mask[y:y + h, x:x + w].astype(np.uint8)
    outline = t & (1 - cv2.erode(t, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE))
    near = cv2.dilate(obs.edges, np.ones((3, 3), np.uint8))
    n = np.count_nonzero(outline)
    return iou, float(np.count_nonzero(outline & near) / n) if n else float("nan")


def _side_px(corners: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)))


def evaluate_detector(n_frames: int = 300, seed: int = 7, rig_path: str | Path | None = None,
                      hand: HandModel | None = None, progress: bool = True, extractor=None,
                      distance_range_m=EVAL_DISTANCE_RANGE_M) -> dict:
    """Render the dollied sequence and score the extractor (default: the shipped classifier
    and the default FeatureConfig). Returns the scores and counts (module docstring)."""
    from services.camera_agent.features import FeatureExtractor
    from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path

    hand = hand or load_hand_model()
    rig = load_rig(rig_path or default_rig_path())
    if extractor is None:
        extractor = FeatureExtractor(hand, RingClassifier.load(default_classifier_path()))
    err2_big: list[float] = []
    err2_all: list[float] = []
    n_markers_visible = n_markers_detected = n_marker_extra = 0
    n_rings_visible = n_rings_found = 0
    n_det = n_det_on_ring = n_correct = n_dup = 0
    n_small_visible = 0
    confusion = np.zeros((N_FINGERS, N_FINGERS), np.int64)
    times_ms: list[float] = []
    ious: list[float] = []
    edge_recall: list[float] = []
    total = n_frames * len(rig.cameras)
    for ef in _progress(render_sequence(hand, seed, n_frames, rig, distance_range_m), total, progress,
                        "detector eval"):
        res = ef.render
        t0 = time.perf_counter()
        obs, dbg = extractor.extract(res.image_bgr, ef.cam.cam_id, ef.t_ns)
        times_ms.append((time.perf_counter() - t0) * 1e3)
        for mid, vis in res.marker_visible.items():
            if mid not in extractor.marker_ids:
                continue
            if vis:
                n_markers_visible += 1
                if mid in obs.markers:
                    n_markers_detected += 1
                    e2 = np.sum((obs.markers[mid] - res.marker_corners_px[mid]) ** 2, axis=1)
                    err2_all.extend(e2.tolist())
                    if _side_px(res.marker_corners_px[mid]) >= CORNER_BAR_MIN_SIDE_PX:
                        err2_big.extend(e2.tolist())
            elif mid in obs.markers:
                n_marker_extra += 1
        visible = res.ring_visible_px >= RING_MIN_VISIBLE_PX
        n_rings_visible += int(visible.sum())
        truth = blob_truth(dbg, res.labels)[dbg.blob_kept] if len(dbg.blob_kept) else np.zeros(0, int)
        pred = np.argmax(obs.tip_probs, axis=1) if obs.n_tips else np.zeros(0, int)
        found = np.zeros(N_FINGERS, bool)
        for tr, pr in zip(truth.tolist(), pred.tolist(), strict=True):
            n_det += 1
            if tr < N_FINGERS:
                n_det_on_ring += 1
                n_dup += int(found[tr])
                found[tr] = True
                n_correct += int(pr == tr)
                confusion[tr, pr] += 1
        n_rings_found += int((found & visible).sum())
        if obs.roi_xywh_px is not None and res.hand_mask.any():
            iou, er = _evidence_scores(obs, res.hand_mask)
            ious.append(iou)
            edge_recall.append(er)
        n_small_visible += int((found & ~visible & (res.ring_visible_px > 0)).sum())

    def rms(e2):
        return float(math.sqrt(np.mean(e2))) if e2 else float("nan")

    def ratio(a, b):
        return float(a / b) if b else float("nan")

    return {
        "corner_rms_px": rms(err2_big),
        "corner_rms_px_all": rms(err2_all),
        "marker_detection_rate": ratio(n_markers_detected, n_markers_visible),
        "ring_recall": ratio(n_rings_found, n_rings_visible),
        "ring_precision": ratio(n_det_on_ring, n_det),
        "ring_class_accuracy": ratio(n_correct, n_det_on_ring),
        "n_images": total,
        "n_markers_visible": n_markers_visible,
        "n_markers_detected": n_markers_detected,
        "n_markers_detected_not_visible": n_marker_extra,
        "n_corner_markers_ge_40px": len(err2_big) // 4,
        "n_rings_visible": n_rings_visible,
        "n_rings_found": n_rings_found,
        "n_detections": n_det,
        "n_detections_on_ring": n_det_on_ring,
        "n_duplicate_detections": n_dup,
        "n_small_rings_found": n_small_visible,
        "ring_min_visible_px": RING_MIN_VISIBLE_PX,
        "confusion": confusion.tolist(),
        "hand_mask_iou_median": float(np.median(ious)) if ious else float("nan"),
        "silhouette_edge_recall_median": float(np.median(edge_recall)) if edge_recall else float("nan"),
        "extract_ms_median": float(np.median(times_ms)) if times_ms else float("nan"),
    }


def compare_corner_refinements(n_frames: int = 150, seed: int = 7, rig_path: str | Path | None = None,
                               hand: HandModel | None = None, methods=None, progress: bool = False) -> dict:
    """Corner RMS (px) of each refinement method on the same rendered markers: those every
    method detected (same ArUco candidates, so the same set), split at the 40 px side."""
    from services.camera_agent.features import CORNER_REFINEMENTS, FeatureConfig, FeatureExtractor

    hand = hand or load_hand_model()
    rig = load_rig(rig_path or default_rig_path())
    methods = tuple(methods or CORNER_REFINEMENTS)
    extractors = {m: FeatureExtractor(hand, None, replace(FeatureConfig(), corner_refinement=m))
                  for m in methods}
    errs: dict[str, dict[str, list[float]]] = {m: {"big": [], "all": []} for m in methods}
    times: dict[str, list[float]] = {m: [] for m in methods}
    total = n_frames * len(rig.cameras)
    n_common = 0
    for ef in _progress(render_sequence(hand, seed, n_frames, rig), total, progress, "corners"):
        res = ef.render
        found = {}
        for m, ex in extractors.items():
            t0 = time.perf_counter()
            found[m] = ex.detect_markers(res.image_bgr)[0]
            times[m].append((time.perf_counter() - t0) * 1e3)
        for mid, vis in res.marker_visible.items():
            if not vis or not all(mid in f for f in found.values()):
                continue
            n_common += 1
            big = _side_px(res.marker_corners_px[mid]) >= CORNER_BAR_MIN_SIDE_PX
            for m in methods:
                e2 = np.sum((found[m][mid] - res.marker_corners_px[mid]) ** 2, axis=1).tolist()
                errs[m]["all"].extend(e2)
                if big:
                    errs[m]["big"].extend(e2)
    out: dict[str, object] = {"n_markers": n_common, "n_markers_ge_40px": len(errs[methods[0]]["big"]) // 4}
    nan = float("nan")
    for m in methods:
        big, every = errs[m]["big"], errs[m]["all"]
        out[m] = {
            "rms_px_ge_40px": float(math.sqrt(np.mean(big))) if big else nan,
            "rms_px_all": float(math.sqrt(np.mean(every))) if every else nan,
            "p95_px_all": float(np.percentile(np.sqrt(every), 95)) if every else nan,
            "markers_ms_median": float(np.median(times[m])),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse
    import json

    p = argparse.ArgumentParser(description="Score the camera agent's feature extraction on rendered frames")
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--rig", type=Path, default=None)
    p.add_argument("--corners", action="store_true", help="compare the corner refinements instead")
    args = p.parse_args(argv)
    if args.corners:
        out = compare_corner_refinements(args.frames, args.seed, args.rig, progress=True)
    else:
        out = evaluate_detector(args.frames, args.seed, args.rig)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
