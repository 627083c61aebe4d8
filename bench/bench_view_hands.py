"""The Foxglove view's cost per frame set with one hand and with two (services/recorder/view.py).

A synthetic 2-camera rig: per frame set two JPEG frames, two features messages, and per hand
a reference and a fused pose (the second hand a shipped left one on `.../left` keys); the
view converts them and every output is serialized, as the recorder and handtrack-live do.
The messages are built beforehand, so only the view is timed. Median of 5 runs of 150 sets,
one and two hands interleaved (the machine is shared: the ratio is the figure to compare).
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from common.messages import PoseMsg, ReferencePoseMsg
from services.recorder.synthetic import SyntheticRig
from services.recorder.view import FoxgloveView, HandModels, encode

SETS = 150
RUNS = 5


def _sets(rig: SyntheticRig, n_hands: int) -> list[list[tuple[str | None, object]]]:
    out = []
    t0 = 1_000_000_000
    for i in range(SETS):
        t = t0 + int(i * 1e9 / 30)
        pose = rig.pose_at(i / 30)
        msgs: list[tuple[str | None, object]] = [(None, rig.frame(c, i, t)) for c in rig.cams]
        msgs += [(None, rig.features(c, pose, i, t)) for c in rig.cams]
        for h in range(n_hands):
            hand_id, key_hand = ("right", None) if h == 0 else ("left", "left")
            p = pose.copy()
            p[1] += 0.12 * h
            ref = ReferencePoseMsg(t, t + 500_000, "world", p, "synthetic", hand_id, hand_id)
            msgs.append((key_hand, ref))
            msgs.append((key_hand, PoseMsg.from_pose_vector(
                p + np.r_[np.zeros(6), np.full(20, 0.01)], t_capture_ns=t, t_publish_ns=t + 20_000_000,
                mode="type2", frame_id="world", seq=i, status="tracking", hand_id=hand_id, side=hand_id)))
        out.append(msgs)
    return out


def _run(rig: SyntheticRig, sets, models: HandModels) -> float:
    view = FoxgloveView(models)
    for cam in rig.cams:
        view.on_message(rig.info(cam, 1_000_000_000), 1_000_000_000)
    t = time.perf_counter()
    for msgs in sets:
        for key_hand, msg in msgs:
            for o in view.on_message(msg, msg.t_capture_ns, key_hand):
                encode(o)
    for o in view.flush():
        encode(o)
    return (time.perf_counter() - t) / SETS * 1e3


def bench_view_hands() -> dict[str, float]:
    rig = SyntheticRig(2)
    models = HandModels()
    models.model_for("left", "left")  # load the shipped left hand outside the timing
    one, two = _sets(rig, 1), _sets(rig, 2)
    t1, t2 = [], []
    for _ in range(RUNS):
        t1.append(_run(rig, one, models))
        t2.append(_run(rig, two, models))
    m1, m2 = statistics.median(t1), statistics.median(t2)
    return {"view_one_hand_ms_per_set": round(m1, 2), "view_two_hands_ms_per_set": round(m2, 2),
            "view_two_over_one_hand": round(m2 / m1, 2)}


if __name__ == "__main__":
    print(bench_view_hands())
