"""Fusion time per frame set: the type2 tracker (two cameras) on the first 8 s of the
evaluation sequence (seed 7), rendered and run through the real feature extractor and the
features message codec, as `handtrack-eval fusion` does. The figure is the wall time of
`Tracker.step` (root pose, hypotheses, scoring, refinement), without the network."""

from __future__ import annotations

import gc
import time

import numpy as np

from common.hand_model import load_hand_model
from common.obs_model import ObservationModel, load_default_prior
from common.rig import default_sim_rig_path, load_rig
from services.eval.fusion_eval import generate_sequence
from services.fusion.tracker import Mode, Tracker, TrackerConfig

FRAMES = 240
SEED = 7
PASSES = 3  # the same frames, each pass from a fresh tracker: the median pass is reported


def bench_fusion() -> dict:
    hand = load_hand_model()
    rig = load_rig(default_sim_rig_path())
    seq = generate_sequence(hand, rig, SEED, FRAMES, progress=False)
    gc.freeze()  # as `handtrack-eval fusion`: the sequence's objects are not rescanned per step
    model = ObservationModel(hand, prior=load_default_prior())
    passes = []
    for _ in range(PASSES):
        tracker = Tracker(hand, model, TrackerConfig(mode=Mode.TYPE2))
        step_ms = []
        for k in range(FRAMES):
            obs = {cid: seq.rendered[cid][k] for cid in rig.cameras}
            t0 = time.perf_counter()
            tracker.step(int(seq.t_ns[k]), obs, rig.cameras)
            step_ms.append((time.perf_counter() - t0) * 1e3)
        passes.append((float(np.percentile(step_ms, 50)), float(np.percentile(step_ms, 99))))
    p50, p99 = sorted(passes)[PASSES // 2]
    return {"fusion_type2_ms_p50": round(p50, 2), "fusion_type2_ms_p99": round(p99, 2)}
