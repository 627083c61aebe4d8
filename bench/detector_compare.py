"""The detector before and after issue 12 on the same rendered frames: `handtrack-eval
detector`'s scores (services.eval.detector_eval.evaluate_detector) for the old configuration
(markers only in glove-colour candidate boxes, corners on encoded values, no colour
reference, OpenCV's bit-cell margin, no re-read) and the current one.

`python -m bench.detector_compare --scene randomised --seed 2000 --scenes 10 --frames 100`
(validation seeds 2000..; report test seeds 3000.. only at the end, sim/seeds.py).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

KEYS = ("marker_found_given_visible", "marker_detection_rate", "corner_rms_px", "ring_recall",
        "ring_precision", "ring_class_accuracy", "ring_recall_by_frame", "hand_mask_iou_median",
        "extract_ms_median")
OLD = dict(marker_search="candidates", ls_linear_light=False, marker_colour_reference=False,
           band_refine=False,
           aruco_cell_margin=0.13, reread_rejected=False)


def main(argv=None) -> int:
    import cv2

    from services.camera_agent.features import FeatureConfig, FeatureExtractor
    from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path
    from services.eval.detector_eval import evaluate_detector

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="randomised", choices=("default", "randomised"))
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--rig", default=None)
    ap.add_argument("--classifier", default=None, help="ring classifier file (default: the shipped one)")
    ap.add_argument("--adapted", default=None,
                    help="ring classifier for frames with the marker's colour model (default: shipped)")
    ap.add_argument("--only", choices=("old", "new"), default=None)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a FeatureConfig field of 'new' (a Python literal), repeatable")
    a = ap.parse_args(argv)
    cv2.setNumThreads(1)
    clf = RingClassifier.load(a.classifier or default_classifier_path())
    adapted = RingClassifier.load(a.adapted) if a.adapted else "default"
    out = {}
    import ast

    new = {}
    for kv in a.set:
        k, sep, v = kv.partition("=")
        if not sep or k not in FeatureConfig.__dataclass_fields__:
            ap.error(f"--set: expected FIELD=VALUE with a FeatureConfig field, got {kv!r}")
        try:
            new[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            ap.error(f"--set {k}: not a Python literal: {v!r}")
    for name, over in (("old", OLD), ("new", new)):
        if a.only and name != a.only:
            continue
        cfg = replace(FeatureConfig(), **over)
        r = evaluate_detector(a.frames, a.seed, a.rig, progress=False, scene=a.scene, n_scenes=a.scenes,
                              extractor_factory=lambda h, cfg=cfg: FeatureExtractor(h, clf, cfg, adapted))
        out[name] = {k: r.get(k) for k in KEYS}
        se = r.get("marker_side_scale_error", {})
        out[name]["marker_side_scale_error_abs_median"] = se.get("abs_median")
        out[name]["marker_side_scale_error_median"] = se.get("median")
        cam_keys = ("marker_found_given_visible", "ring_recall", "ring_precision", "ring_class_accuracy")
        out[name]["per_camera"] = {
            c: {**{k: v.get(k) for k in cam_keys},
                "marker_side_scale_error_abs_median": v["marker_side_scale_error"].get("abs_median")}
            for c, v in r.get("per_camera", {}).items()}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
