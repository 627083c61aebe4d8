"""The agent's cost of two detector configurations, paired on the same frames: thread CPU
time of `extract` + JPEG (as `bench_agent`), each frame through the old and the new
configuration in turn, the fastest of `--passes` passes per frame, so other jobs on a loaded
machine inflate it little. Frames: `bench_agent`'s default-scene frames and 10 randomised
test scenes x 2 frames per camera (timing only; no figure is tuned on them), each frame as its
rig camera (the agent's state is per camera).

`python -m bench.agent_paired --old ring_colour_candidates=False --old-adapted FILE`; another
build's code: `git show main:services/camera_agent/features.py > /tmp/f.py` and
`python -m bench.agent_paired --old-code /tmp/f.py`.
"""

from __future__ import annotations

import argparse
import ast
import json
import time
from dataclasses import replace


def _overrides(ap, items, fields) -> dict:
    out = {}
    for kv in items:
        k, sep, v = kv.partition("=")
        if not sep or k not in fields:
            ap.error(f"expected FIELD=VALUE with a FeatureConfig field, got {kv!r}")
        try:
            out[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            ap.error(f"{k}: not a Python literal: {v!r}")
    return out


def _load_code(ap, path: str):
    """The module of another build's features.py (imports of the project resolve to this one)."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location("_agent_paired_old_features", path)
    if spec is None or spec.loader is None:
        ap.error(f"--old-code: not a Python file: {path!r}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    try:
        spec.loader.exec_module(mod)
    except (OSError, SyntaxError, ImportError) as e:
        ap.error(f"--old-code: {e}")
    if not hasattr(mod, "FeatureExtractor") or not hasattr(mod, "FeatureConfig"):
        ap.error(f"--old-code: {path!r} has no FeatureExtractor / FeatureConfig")
    return mod


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", action="append", default=[], metavar="FIELD=VALUE",
                    help="FeatureConfig override of the old configuration (repeatable)")
    ap.add_argument("--new", action="append", default=[], metavar="FIELD=VALUE",
                    help="FeatureConfig override of the new configuration (repeatable)")
    ap.add_argument("--old-adapted", default=None,
                    help="adapted ring classifier of the old one (default: shipped)")
    ap.add_argument("--old-code", default=None, metavar="FILE",
                    help="features.py of another build for the old configuration (default: this one)")
    ap.add_argument("--passes", type=int, default=4)
    ap.add_argument("--one-camera-id", action="store_true",
                    help="every frame as camera 'bench' (before 17 Dec: the rig's two cameras' "
                         "track, held place and quiet-zone wait mixed)")
    a = ap.parse_args(argv)
    if a.passes < 1:
        ap.error("--passes: expected >= 1")

    import cv2
    import numpy as np

    from bench.bench_agent import JPEG_QUALITY, N_FRAMES, _cam_ids, _rig_frames
    from common.hand_model import load_hand_model
    from common.rig import load_rig
    from services.camera_agent.features import FeatureConfig, FeatureExtractor
    from services.camera_agent.ring_classifier import RingClassifier, default_classifier_path
    from sim.seeds import TEST_SEEDS
    from sim.sequence import default_rig_path, render_sequence

    mods = {"old": _load_code(ap, a.old_code) if a.old_code else None, "new": None}
    config = {w: m.FeatureConfig if m else FeatureConfig for w, m in mods.items()}
    extractor = {w: m.FeatureExtractor if m else FeatureExtractor for w, m in mods.items()}
    cfgs = {w: replace(config[w](), **_overrides(ap, items, config[w].__dataclass_fields__))
            for w, items in (("old", a.old), ("new", a.new))}
    try:
        old_adapted = RingClassifier.load(a.old_adapted) if a.old_adapted else "default"
    except (OSError, ValueError) as e:
        ap.error(f"--old-adapted: {e}")
    adapted = {"old": old_adapted, "new": "default"}
    hand, rig = load_hand_model(), load_rig(default_rig_path())
    clf = RingClassifier.load(default_classifier_path())
    scenes = {"default": [(0, hand, im) for im in _rig_frames(hand, rig, N_FRAMES, dolly=False)],
              "randomised": [(k, ef.hand, ef.render.image_bgr) for k, s in enumerate(TEST_SEEDS[:10])
                             for ef in render_sequence(hand, s, 2, rig, scene="randomised")]}
    cams = {name: ["bench"] * len(f) if a.one_camera_id else _cam_ids(rig, len(f))
            for name, f in scenes.items()}
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    out = {}
    try:
        for name, frames in scenes.items():
            cpu = {"old": [], "new": []}
            for _ in range(a.passes):
                for which in ("old", "new"):
                    exs: dict = {}  # one extractor per scene, fresh each pass
                    ms = []
                    for i, ((k, h, img), cam) in enumerate(zip(frames, cams[name], strict=True)):
                        ex = exs.setdefault(k, extractor[which](h, clf, cfgs[which], adapted[which]))
                        c0 = time.thread_time()
                        ex.extract(img, cam, i)
                        cv2.imencode(".jpg", img, params)
                        ms.append((time.thread_time() - c0) * 1e3)
                    cpu[which].append(ms)
            o, n = np.min(cpu["old"], axis=0), np.min(cpu["new"], axis=0)
            out[name] = {"old_cpu_ms_median": float(np.median(o)), "new_cpu_ms_median": float(np.median(n)),
                         "paired_diff_ms_median": float(np.median(n - o)),
                         "old_cpu_ms_mean": float(np.mean(o)), "new_cpu_ms_mean": float(np.mean(n)),
                         "old_cpu_ms_p90": float(np.percentile(o, 90)),
                         "new_cpu_ms_p90": float(np.percentile(n, 90)),
                         "n_frames": len(frames)}
    finally:
        cv2.setNumThreads(threads)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
