"""Fusion time for one and two hands (issue 19): the two-hand evaluation sequence of
`handtrack-eval fusion --hands both` (the shipped right and left hands side by side, features
projected from both with 0.3 px noise, type2 on the 2-camera sim rig), CPU time of the
calling thread per frame set (time.thread_time), median over FRAMES frame sets. The one-hand
and the two-hand trackers step in turn on each frame set, so that both medians see the same
machine load (on the shared 2-core machine, one run after the other gave ratios of 1.9-2.7
for the same code within minutes).

- `fusion_type2_cpu_ms_p50_one_hand`: the right hand alone on its own features;
- `fusion_type2_cpu_ms_p50_two_hands`: both hands at once on the merged features
  (MultiHandTracker: routing, occluders, two trackers);
- `fusion_two_hands_ratio`: their ratio (issue 19's bar: <= 2.2);
- `..._rendered`: the same on features extracted from rendered frames (RENDERED_FRAMES frames
  of the two-hand motion, check seed RENDERED_SEED; the one hand: the same motion rendered with
  only the right glove drawn), with `fusion_type2_cpu_ms_p50_left_alone_rendered` beside it
  (the left glove alone, stepped in the same turns) and `fusion_two_hands_ratio_rendered_mean`
  (two hands over the mean of the two hands alone: on rendered frames the left hand alone
  costs more than the right, 5.8 / 4.4 ms in the first run).
"""

from __future__ import annotations

import gc
import time

import numpy as np

from common.hand_model import load_default_hand
from common.obs_model import ObservationModel, load_default_prior
from common.observation import ideal_observation
from common.rig import default_sim_rig_path, load_rig
from services.eval.hands_eval import IDEAL_NOISE_PX, merge_observations, two_hand_poses
from services.fusion.hands import MultiHandTracker
from services.fusion.tracker import Mode, Tracker, TrackerConfig

FRAMES = 200
SEED = 7
RENDERED_FRAMES = 90
RENDERED_SEED = 11  # a check seed: 7 and 21 are the reported ones


def _cpu_p50(runs: list[tuple[MultiHandTracker, dict | list]], t_ns, cams) -> list[float]:
    """Per (tracker, its features: cam_id -> per-frame observations, or per-frame {cam_id: obs}):
    the median CPU ms of its step, the trackers in turn per frame set."""
    cpu = [[] for _ in runs]
    for k in range(len(t_ns)):
        for (multi, features), out in zip(runs, cpu, strict=True):
            obs = features[k] if isinstance(features, list) else {cid: features[cid][k] for cid in cams}
            c0 = time.thread_time()
            multi.step(int(t_ns[k]), obs, cams)
            out.append((time.thread_time() - c0) * 1e3)
    return [float(np.median(c)) for c in cpu]


def bench_hands() -> dict[str, float]:
    hands = [load_default_hand("right"), load_default_hand("left")]
    rig = load_rig(default_sim_rig_path())
    prior = load_default_prior()
    cams = dict(rig.cameras)
    t_ns, truths = two_hand_poses(hands, SEED, FRAMES)
    rng = np.random.default_rng([SEED, 99])
    own = [{cid: [ideal_observation(p, cam, h, int(t), IDEAL_NOISE_PX, rng)
                  for t, p in zip(t_ns, truth, strict=True)]
            for cid, cam in cams.items()} for h, truth in zip(hands, truths, strict=True)]
    merged = {cid: [merge_observations([own[0][cid][k], own[1][cid][k]]) for k in range(FRAMES)]
              for cid in cams}
    gc.collect()
    gc.freeze()

    config = TrackerConfig(mode=Mode.TYPE2, reference_cam=rig.reference_camera_id)

    def trackers(hs):
        return MultiHandTracker(hs, [Tracker(h, ObservationModel(h, prior=prior), config) for h in hs])

    _cpu_p50([(trackers(hands[:1]), own[0]), (trackers(hands), merged)], t_ns[:20], cams)  # warm-up
    one, two = _cpu_p50([(trackers(hands[:1]), own[0]), (trackers(hands), merged)], t_ns, cams)
    gc.unfreeze()
    out = {"fusion_type2_cpu_ms_p50_one_hand": one, "fusion_type2_cpu_ms_p50_two_hands": two,
           "fusion_two_hands_ratio": two / one}

    from services.eval.hands_eval import rendered_frames

    def frames(drawn):
        return rendered_frames(hands, rig, RENDERED_SEED, RENDERED_FRAMES, "independent", False, drawn)

    (t_r, obs_right, _), (_, obs_left, _) = frames(["right"]), frames(["left"])
    obs_both = frames(None)[1]
    runs = [(trackers(hands[:1]), obs_right), (trackers(hands[1:]), obs_left), (trackers(hands), obs_both)]
    one, left, two = _cpu_p50(runs, t_r, cams)
    out.update({"fusion_type2_cpu_ms_p50_one_hand_rendered": one,
                "fusion_type2_cpu_ms_p50_left_alone_rendered": left,
                "fusion_type2_cpu_ms_p50_two_hands_rendered": two,
                "fusion_two_hands_ratio_rendered": two / one,
                "fusion_two_hands_ratio_rendered_mean": two / (0.5 * (one + left))})
    return out
