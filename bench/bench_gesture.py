"""gesture-service's cost per pose: what `GestureService.process` does for one `fusion/pose`
(the pose message to a 26-vector, the recogniser's step, the state message and any event
message, both encoded), with the shipped gesture set, over a scripted sequence of every
built-in gesture (sim/gestures.py, a validation seed). CPU time of the calling thread
(`time.thread_time_ns`), so a machine shared with other jobs inflates it little; the wall
time is reported too. Frames that end a movement run the template matching; they are about
1 in 40 here, so they set the p99.
"""

from __future__ import annotations

import time

import numpy as np

from common.hand_model import load_hand_model
from common.messages import PoseMsg
from services.gesture.recogniser import GestureSet, Recogniser
from services.gesture.service import GestureService, default_gesture_set_path
from sim.gestures import BUILTIN_KINDS, SEED_RANGES, GestureScript, frame_times_ns

SEED = SEED_RANGES["validation"].start + 900  # the test range is for the held-out figure only
INSTANCES = 3 * len(BUILTIN_KINDS)


def bench_gesture() -> dict:
    hand = load_hand_model()
    script = GestureScript(hand, SEED, BUILTIN_KINDS, n_instances=INSTANCES)
    t = frame_times_ns(script)
    poses = script.pose(t)
    msgs = [PoseMsg.from_pose_vector(p, t_capture_ns=int(tc), t_publish_ns=int(tc) + 1, mode="type2",
                                     frame_id="world", seq=k, status="tracking")
            for k, (tc, p) in enumerate(zip(t, poses, strict=True))]
    svc = GestureService(Recogniser(hand, GestureSet.load(default_gesture_set_path())), "bench")
    cpu_ms, wall_ms, event_cpu_ms, n_events = [], [], [], 0
    for m in msgs:
        c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
        state, events = svc.process(m)
        state.encode()
        for e in events:
            e.encode()
        c1, w1 = time.thread_time_ns(), time.perf_counter_ns()
        cpu_ms.append((c1 - c0) / 1e6)
        wall_ms.append((w1 - w0) / 1e6)
        if events:
            event_cpu_ms.append(cpu_ms[-1])
            n_events += len(events)
    cpu = np.array(cpu_ms)
    return {
        "gesture_cpu_ms_per_pose_p50": round(float(np.percentile(cpu, 50)), 4),
        "gesture_cpu_ms_per_pose_p99": round(float(np.percentile(cpu, 99)), 4),
        "gesture_cpu_ms_event_pose_p50": round(float(np.median(event_cpu_ms)), 4) if event_cpu_ms else None,
        "gesture_wall_ms_per_pose_p99": round(float(np.percentile(wall_ms, 99)), 4),
        "gesture_bench_poses": len(msgs),
        "gesture_bench_events": n_events,
        "gesture_bench_instances": INSTANCES,
    }


if __name__ == "__main__":
    import json

    print(json.dumps(bench_gesture(), indent=1))
