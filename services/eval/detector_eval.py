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
- `marker_detection_rate`: detected / visible (renderer's `marker_visible`: facing, corners
  unoccluded, >= 95 % of the face unoccluded); `marker_found_given_visible`: the same over
  visible markers whose true side is >= `MARKER_MIN_SIDE_PX` (a randomised scene puts small
  markers up to 1.2 m away, below what any ArUco decoder resolves).
- `marker_side_scale_error`: detected side length / true side length - 1 (mean of the four
  sides, px), of detected visible markers: median, median |error| and the median per blur
  level (`blur_level` of the frame's effective blur sigma; 0 on the default scene).
- `marker_range_scale_error`: the same for the camera-to-marker distance, from the detected
  corners by square-marker PnP against the renderer's true distance (a marker found too
  small comes out too far).
- `ring_recall`: visible rings (>= `RING_MIN_VISIBLE_PX` labelled pixels) with a detection
  on them / visible rings. A detection is "on ring f" when most of its blob's pixels carry
  `ring_label(f)` in the renderer's labels buffer (the same rule labels the training data).
  `ring_recall_by_visible_px`: the same per size of the ring's visible part (pixels).
  `ring_recall_by_frame`: the same over the frames where a palm marker was detected
  (`marker_found`), where one is visible in the truth (`marker_visible`), and where none
  is (`no_marker_visible`: palm turned away or covered; the rings there can only be found
  without the marker, from the camera's colour model and where it last saw the marker).
- `ring_precision`: detections on a ring / detections.
- `ring_class_accuracy`: detections on ring f whose most probable class is f / detections
  on a ring.
- `hand_mask_iou_median` (hand mask vs the rendered hand) and
  `silhouette_edge_recall_median` (true silhouette pixels with a Canny edge within 1 px):
  the evidence maps of the observation model.
- `per_camera`: the main scores per rig camera.

`scene="randomised"` scores randomised scenes (`sim.scene`) instead, by default on the first
`DEFAULT_N_SCENES` test seeds (`sim.seeds.TEST_SEEDS`).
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
    render_scenes,
    render_sequence,
)

CORNER_BAR_MIN_SIDE_PX = 40.0
RING_MIN_VISIBLE_PX = 8
RING_SIZE_BINS_PX = (RING_MIN_VISIBLE_PX, 20, 50, 150)  # ring_recall_by_visible_px: labelled pixels
MARKER_MIN_SIDE_PX = 15.0  # marker_found_given_visible: a 6-cell ArUco face at >= 2.5 px per cell
DEFAULT_SEED = 7  # the default scene's evaluation sequence
DEFAULT_N_SCENES = 20  # randomised: scenes per evaluation (frames split evenly)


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


def _pnp_range_m(corners_px: np.ndarray, side_m: float, cam) -> float | None:
    """Camera-to-marker-centre distance (m) from four detected corners (ArUco order), by
    OpenCV's square-marker PnP (IPPE) with the camera's intrinsics and distortion."""
    import cv2

    h = side_m / 2
    obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], np.float64)
    ok, _rvec, tvec = cv2.solvePnP(obj, np.asarray(corners_px, np.float64).reshape(4, 1, 2), cam.K,
                                   np.asarray(cam.dist, np.float64), flags=cv2.SOLVEPNP_IPPE_SQUARE)
    return float(np.linalg.norm(tvec)) if ok else None


def _side_px(corners: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)))


BLUR_LEVELS_PX = (0.5, 1.0, 1.5, 2.0)  # edges of the blur-sigma bins of marker_side_scale_error


def blur_level(sigma_px: float) -> str:
    """Name of the blur bin of an effective blur sigma (px): '<0.5', '0.5-1', ..., '>=2'."""
    edges = BLUR_LEVELS_PX
    if sigma_px < edges[0]:
        return f"<{edges[0]:g}"
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        if sigma_px < b:
            return f"{a:g}-{b:g}"
    return f">={edges[-1]:g}"


def _blur_names() -> list[str]:
    e = BLUR_LEVELS_PX
    return [f"<{e[0]:g}"] + [f"{a:g}-{b:g}" for a, b in zip(e[:-1], e[1:], strict=True)] + [f">={e[-1]:g}"]


class DetectorScores:
    """Running detector scores of one camera (or all): `add` each frame, `report` at the end."""

    def __init__(self) -> None:
        self.err2_big: list[float] = []
        self.err2_all: list[float] = []
        self.n_images = 0
        self.n_markers_visible = self.n_markers_detected = self.n_marker_extra = 0
        self.n_markers_resolvable = self.n_markers_resolvable_detected = 0
        self.n_rings_visible = self.n_rings_found = 0
        # the same split by frame: a palm marker detected / one visible (truth) / none visible
        self.n_rings_visible_marker_found = self.n_rings_found_marker_found = 0
        self.n_rings_visible_marker_visible = self.n_rings_found_marker_visible = 0
        self.n_rings_visible_no_marker_visible = self.n_rings_found_no_marker_visible = 0
        self.ring_bin_visible = np.zeros(len(RING_SIZE_BINS_PX), np.int64)
        self.ring_bin_found = np.zeros(len(RING_SIZE_BINS_PX), np.int64)
        self.n_det = self.n_det_on_ring = self.n_correct = self.n_dup = 0
        self.n_small_visible = 0
        self.confusion = np.zeros((N_FINGERS, N_FINGERS), np.int64)
        self.times_ms: list[float] = []
        self.ious: list[float] = []
        self.edge_recall: list[float] = []
        self.scale_err: list[float] = []
        self.scale_blur: list[str] = []
        self.range_err: list[float] = []
        self.range_blur: list[str] = []

    def merge(self, other: DetectorScores) -> None:
        """Add another DetectorScores' counts and samples to this one."""
        for k, v in vars(other).items():
            mine = getattr(self, k)
            if isinstance(v, list):
                mine.extend(v)
            elif isinstance(v, np.ndarray):
                mine += v
            else:
                setattr(self, k, mine + v)

    def add(self, res, obs, dbg, marker_ids, elapsed_ms: float, cam=None, hand=None) -> None:
        """Score one frame; with `cam` and `hand` also the marker range error (PnP on the
        detected corners vs the true camera-to-marker distance)."""
        self.n_images += 1
        self.times_ms.append(elapsed_ms)
        blur = blur_level(float(res.info.get("blur_sigma_px", 0.0)))
        for mid, vis in res.marker_visible.items():
            if mid not in marker_ids:
                continue
            if vis:
                self.n_markers_visible += 1
                true_side = _side_px(res.marker_corners_px[mid])
                resolvable = true_side >= MARKER_MIN_SIDE_PX
                self.n_markers_resolvable += int(resolvable)
                if mid in obs.markers:
                    self.n_markers_detected += 1
                    self.n_markers_resolvable_detected += int(resolvable)
                    e2 = np.sum((obs.markers[mid] - res.marker_corners_px[mid]) ** 2, axis=1)
                    self.err2_all.extend(e2.tolist())
                    if true_side >= CORNER_BAR_MIN_SIDE_PX:
                        self.err2_big.extend(e2.tolist())
                    self.scale_err.append(_side_px(obs.markers[mid]) / true_side - 1.0)
                    self.scale_blur.append(blur)
                    true_range = res.info.get("marker_range_m", {}).get(mid)
                    if cam is not None and hand is not None and true_range:
                        est = _pnp_range_m(obs.markers[mid], hand.marker(mid).side_m, cam)
                        if est is not None:
                            self.range_err.append(est / true_range - 1.0)
                            self.range_blur.append(blur)
            elif mid in obs.markers:
                self.n_marker_extra += 1
        visible = res.ring_visible_px >= RING_MIN_VISIBLE_PX
        self.n_rings_visible += int(visible.sum())
        truth = blob_truth(dbg, res.labels)[dbg.blob_kept] if len(dbg.blob_kept) else np.zeros(0, int)
        pred = np.argmax(obs.tip_probs, axis=1) if obs.n_tips else np.zeros(0, int)
        found = np.zeros(N_FINGERS, bool)
        for tr, pr in zip(truth.tolist(), pred.tolist(), strict=True):
            self.n_det += 1
            if tr < N_FINGERS:
                self.n_det_on_ring += 1
                self.n_dup += int(found[tr])
                found[tr] = True
                self.n_correct += int(pr == tr)
                self.confusion[tr, pr] += 1
        self.n_rings_found += int((found & visible).sum())
        n_vis, n_found = int(visible.sum()), int((found & visible).sum())
        if any(m in obs.markers for m in marker_ids):
            self.n_rings_visible_marker_found += n_vis
            self.n_rings_found_marker_found += n_found
        if any(v for m, v in res.marker_visible.items() if m in marker_ids):
            self.n_rings_visible_marker_visible += n_vis
            self.n_rings_found_marker_visible += n_found
        else:
            self.n_rings_visible_no_marker_visible += n_vis
            self.n_rings_found_no_marker_visible += n_found
        bins = np.searchsorted(RING_SIZE_BINS_PX, res.ring_visible_px, side="right") - 1
        ok = visible & (bins >= 0)
        np.add.at(self.ring_bin_visible, bins[ok], 1)
        np.add.at(self.ring_bin_found, bins[ok & found], 1)
        if obs.roi_xywh_px is not None and res.hand_mask.any():
            iou, er = _evidence_scores(obs, res.hand_mask)
            self.ious.append(iou)
            if er == er:  # NaN: no true silhouette inside the ROI
                self.edge_recall.append(er)
        self.n_small_visible += int((found & ~visible & (res.ring_visible_px > 0)).sum())

    def scale_error(self, errors: list[float] | None = None, blurs: list[str] | None = None) -> dict:
        """Marker side scale error (detected side / true side - 1) of detected visible markers:
        median, median |error|, and the median per blur level (effective sigma, px)."""
        e = np.asarray(self.scale_err if errors is None else errors, float)
        nan = float("nan")
        by = {}
        blur = np.asarray(self.scale_blur if blurs is None else blurs)
        for name in _blur_names():
            sel = e[blur == name] if len(e) else e
            by[name] = {"median": float(np.median(sel)) if len(sel) else nan, "n": int(len(sel))}
        return {"median": float(np.median(e)) if len(e) else nan,
                "abs_median": float(np.median(np.abs(e))) if len(e) else nan,
                "n": int(len(e)), "by_blur_sigma_px": by}

    def report(self) -> dict:
        def rms(e2):
            return float(math.sqrt(np.mean(e2))) if e2 else float("nan")

        def ratio(a, b):
            return float(a / b) if b else float("nan")

        return {
            "corner_rms_px": rms(self.err2_big),
            "corner_rms_px_all": rms(self.err2_all),
            "marker_detection_rate": ratio(self.n_markers_detected, self.n_markers_visible),
            "marker_found_given_visible": ratio(self.n_markers_resolvable_detected,
                                                self.n_markers_resolvable),
            "marker_side_scale_error": self.scale_error(),
            "marker_range_scale_error": self.scale_error(self.range_err, self.range_blur),
            "ring_recall": ratio(self.n_rings_found, self.n_rings_visible),
            "ring_recall_by_visible_px": {
                f">={lo}" if k == len(RING_SIZE_BINS_PX) - 1 else f"{lo}-{RING_SIZE_BINS_PX[k + 1]}":
                    {"recall": ratio(int(self.ring_bin_found[k]), int(self.ring_bin_visible[k])),
                     "n": int(self.ring_bin_visible[k])}
                for k, lo in enumerate(RING_SIZE_BINS_PX)},
            "ring_recall_by_frame": {
                "marker_found": {"recall": ratio(self.n_rings_found_marker_found,
                                                 self.n_rings_visible_marker_found),
                                 "n": self.n_rings_visible_marker_found},
                "marker_visible": {"recall": ratio(self.n_rings_found_marker_visible,
                                                   self.n_rings_visible_marker_visible),
                                   "n": self.n_rings_visible_marker_visible},
                "no_marker_visible": {"recall": ratio(self.n_rings_found_no_marker_visible,
                                                      self.n_rings_visible_no_marker_visible),
                                      "n": self.n_rings_visible_no_marker_visible}},
            "ring_precision": ratio(self.n_det_on_ring, self.n_det),
            "ring_class_accuracy": ratio(self.n_correct, self.n_det_on_ring),
            "n_images": self.n_images,
            "n_markers_visible": self.n_markers_visible,
            "n_markers_detected": self.n_markers_detected,
            "n_markers_detected_not_visible": self.n_marker_extra,
            "n_markers_visible_ge_min_side": self.n_markers_resolvable,
            "marker_min_side_px": MARKER_MIN_SIDE_PX,
            "n_corner_markers_ge_40px": len(self.err2_big) // 4,
            "n_rings_visible": self.n_rings_visible,
            "n_rings_found": self.n_rings_found,
            "n_detections": self.n_det,
            "n_detections_on_ring": self.n_det_on_ring,
            "n_duplicate_detections": self.n_dup,
            "n_small_rings_found": self.n_small_visible,
            "ring_min_visible_px": RING_MIN_VISIBLE_PX,
            "confusion": self.confusion.tolist(),
            "hand_mask_iou_median": float(np.median(self.ious)) if self.ious else float("nan"),
            "silhouette_edge_recall_median": (float(np.median(self.edge_recall)) if self.edge_recall
                                              else float("nan")),
            "extract_ms_median": float(np.median(self.times_ms)) if self.times_ms else float("nan"),
        }


PER_CAMERA_KEYS = ("marker_found_given_visible", "marker_side_scale_error", "marker_range_scale_error",
                   "corner_rms_px_all", "ring_recall_by_frame",
                   "marker_detection_rate", "ring_recall", "ring_precision", "ring_class_accuracy",
                   "n_images", "n_markers_visible", "n_markers_visible_ge_min_side", "n_rings_visible",
                   "hand_mask_iou_median")


def evaluate_detector(n_frames: int = 300, seed: int | None = None, rig_path: str | Path | None = None,
                      hand: HandModel | None = None, progress: bool = True, extractor=None,
                      distance_range_m=None, scene: str = "default", n_scenes: int = DEFAULT_N_SCENES,
                      extractor_factory=None) -> dict:
    """Render the dollied sequence and score the extractor (default: the shipped classifier
    and the default FeatureConfig). Returns the scores and counts (module docstring), pooled
    and per camera (`per_camera`).

    `scene="default"`: one sequence of `n_frames` frames, motion seed `seed` (default 7).
    `scene="randomised"`: `n_scenes` randomised scenes (seeds `seed`, `seed` + 1, ...; default
    the first test seeds, `sim.seeds.TEST_SEEDS`) of `n_frames // n_scenes` frames each, each
    with its own scaled hand; the extractor is `extractor` for all, else
    `extractor_factory(hand)` per scene (default: `FeatureExtractor(hand, shipped classifier)`)."""
    from services.camera_agent.features import FeatureExtractor
    from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path
    from sim.seeds import TEST_SEEDS

    hand = hand or load_hand_model()
    rig = load_rig(rig_path or default_rig_path())
    if extractor_factory is None:
        clf = RingClassifier.load(default_classifier_path()) if extractor is None else None

        def extractor_factory(h):
            return extractor if extractor is not None else FeatureExtractor(h, clf)

    if scene == "default":
        seed = DEFAULT_SEED if seed is None else int(seed)
        seeds = [seed]
        per_scene = n_frames
        dr = EVAL_DISTANCE_RANGE_M if distance_range_m is None else distance_range_m
    elif scene == "randomised":
        seed = TEST_SEEDS.start if seed is None else int(seed)
        n_scenes = max(1, min(int(n_scenes), n_frames))
        seeds = list(range(seed, seed + n_scenes))
        per_scene = max(1, n_frames // n_scenes)
        dr = distance_range_m
    else:
        raise ValueError(f"scene: expected 'default' or 'randomised', got {scene!r}")
    pooled = DetectorScores()
    per_cam = {cid: DetectorScores() for cid in rig.cameras}
    total = per_scene * len(seeds) * len(rig.cameras)
    current: tuple[int | None, object] = (None, None)
    frames = render_scenes(hand, seeds, per_scene, rig, scene=scene, distance_range_m=dr)
    for ef in _progress(frames, total, progress, "detector eval"):
        if current[0] != ef.scene_seed or current[1] is None:
            current = (ef.scene_seed, extractor_factory(ef.hand or hand))
        ex = current[1]
        t0 = time.perf_counter()
        obs, dbg = ex.extract(ef.render.image_bgr, ef.cam.cam_id, ef.t_ns)
        ms = (time.perf_counter() - t0) * 1e3
        pooled.add(ef.render, obs, dbg, ex.marker_ids, ms, ef.cam, ef.hand or hand)
        per_cam[ef.cam.cam_id].add(ef.render, obs, dbg, ex.marker_ids, ms, ef.cam, ef.hand or hand)
    out = pooled.report()
    out["per_camera"] = {cid: {k: sc.report()[k] for k in PER_CAMERA_KEYS} for cid, sc in per_cam.items()}
    out["scene"] = scene
    out["seeds"] = seeds if len(seeds) <= 8 else f"{seeds[0]}..{seeds[-1]}"
    out["frames_per_scene"] = per_scene
    out["rig"] = rig.name
    return out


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
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--scene", choices=["default", "randomised"], default="default")
    p.add_argument("--rig", type=Path, default=None)
    p.add_argument("--corners", action="store_true", help="compare the corner refinements instead")
    args = p.parse_args(argv)
    if args.corners:
        out = compare_corner_refinements(args.frames, args.seed or DEFAULT_SEED, args.rig, progress=True)
    else:
        out = evaluate_detector(args.frames, args.seed, args.rig, scene=args.scene)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
