"""Fusion time per frame set: the type2 tracker on rendered frames run through the real feature
extractor and the features message codec, as `handtrack-eval fusion` does, without the network.

- `fusion_type2_ms_p50`, `_p99`: two cameras (the sim rig), the first 8 s of the evaluation
  sequence (seed 7), wall time of `Tracker.step`; `fusion_type2_cpu_ms_*` the same steps'
  CPU time of the calling thread (time.thread_time), which other jobs on the machine inflate
  much less than wall time.
- `fusion_type2_ms_p50_by_cameras`, `fusion_type2_cpu_ms_p50_by_cameras`: 1, 2, 4 and 8 cameras
  evenly on a ring around the hand (services/calibrate/sim.ring_rig(8); 1, 2 and 4 cameras are
  every 8th, 4th and 2nd of them, i.e. ring rigs themselves), 3 s of the same motion.
- `fusion_type2_kib_per_camera`: memory per camera: the tracemalloc peak of one step (its
  temporaries) and the frame set's observations (edge map and hand mask per camera), as the
  slope over the camera counts.
"""

from __future__ import annotations

import gc
import time
import tracemalloc

import numpy as np

from common.hand_model import load_hand_model
from common.obs_model import ObservationModel, load_default_prior
from common.rig import Rig, default_sim_rig_path, load_rig
from services.calibrate.sim import ring_rig
from services.eval.fusion_eval import generate_sequence
from services.fusion.tracker import Mode, Status, Tracker, TrackerConfig

FRAMES = 240
SEED = 7
PASSES = 3  # the same frames, each pass from a fresh tracker: the median pass is reported
RING_FRAMES = 90
RING_CAMERAS = (1, 2, 4, 8)


def _run(hand, model, rig: Rig, seq, frames: int, passes: int) -> tuple[list[float], list[float], float]:
    """Median pass's wall p50, p99 and CPU p50, p99 (ms), and the tracked share."""
    passes_out = []
    for _ in range(passes):
        tracker = Tracker(hand, model, TrackerConfig(mode=Mode.TYPE2))
        wall, cpu, tracked = [], [], 0
        for k in range(frames):
            obs = {cid: seq.rendered[cid][k] for cid in rig.cameras}
            t0, c0 = time.perf_counter(), time.thread_time()
            res = tracker.step(int(seq.t_ns[k]), obs, rig.cameras)
            cpu.append((time.thread_time() - c0) * 1e3)
            wall.append((time.perf_counter() - t0) * 1e3)
            tracked += res.status == Status.TRACKING
        passes_out.append(([float(np.percentile(wall, 50)), float(np.percentile(wall, 99))],
                           [float(np.percentile(cpu, 50)), float(np.percentile(cpu, 99))], tracked / frames))
    return sorted(passes_out, key=lambda p: p[1][0])[passes // 2]


def _step_peak_kib(hand, model, rig: Rig, seq, frames: int) -> float:
    """Median tracemalloc peak of one step (KiB), after a warm-up step."""
    tracker = Tracker(hand, model, TrackerConfig(mode=Mode.TYPE2))
    peaks = []
    tracemalloc.start()
    for k in range(frames):
        obs = {cid: seq.rendered[cid][k] for cid in rig.cameras}
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        tracker.step(int(seq.t_ns[k]), obs, rig.cameras)
        peaks.append((tracemalloc.get_traced_memory()[1] - base) / 1024)
    tracemalloc.stop()
    return float(np.median(peaks[1:]))


def _observation_kib(seq, rig: Rig) -> float:
    """Mean size of one frame set's observation arrays (KiB)."""
    total = 0
    for cid in rig.cameras:
        for o in seq.rendered[cid]:
            arrays = (o.edges, o.hand_mask, o.tip_centers_px, o.tip_probs)
            total += sum(a.nbytes for a in arrays if a is not None)
    return total / len(seq.t_ns) / 1024


def bench_fusion() -> dict:
    hand = load_hand_model()
    model = ObservationModel(hand, prior=load_default_prior())
    rig = load_rig(default_sim_rig_path())
    seq = generate_sequence(hand, rig, SEED, FRAMES, progress=False)
    gc.freeze()  # as `handtrack-eval fusion`: the sequence's objects are not rescanned per step
    (p50, p99), (c50, c99), _ = _run(hand, model, rig, seq, FRAMES, PASSES)
    out = {"fusion_type2_ms_p50": round(p50, 2), "fusion_type2_ms_p99": round(p99, 2),
           "fusion_type2_cpu_ms_p50": round(c50, 2), "fusion_type2_cpu_ms_p99": round(c99, 2)}
    ring = ring_rig(max(RING_CAMERAS), radius_m=0.67, height_m=0.3)
    ring_seq = generate_sequence(hand, ring, SEED, RING_FRAMES, progress=False)
    gc.freeze()
    wall_by, cpu_by, tracked_by, peak_by, obs_by = {}, {}, {}, {}, {}
    for n in RING_CAMERAS:
        every = max(RING_CAMERAS) // n
        sub = Rig(name=f"ring{n}", cameras={c: ring.cameras[c] for c in list(ring.cameras)[::every]})
        (w50, _), (cp50, _), tracked = _run(hand, model, sub, ring_seq, RING_FRAMES, PASSES)
        wall_by[str(n)], cpu_by[str(n)], tracked_by[str(n)] = round(w50, 2), round(cp50, 2), round(tracked, 3)
        peak_by[n] = _step_peak_kib(hand, model, sub, ring_seq, 20)
        obs_by[n] = _observation_kib(ring_seq, sub)
    counts = np.array(RING_CAMERAS, float)
    out["fusion_type2_ms_p50_by_cameras"] = wall_by
    out["fusion_type2_cpu_ms_p50_by_cameras"] = cpu_by
    out["fusion_type2_tracked_share_by_cameras"] = tracked_by
    out["fusion_type2_step_peak_kib_by_cameras"] = {str(n): round(v, 1) for n, v in peak_by.items()}
    out["fusion_type2_kib_per_camera"] = {
        "step_peak": round(float(np.polyfit(counts, [peak_by[n] for n in RING_CAMERAS], 1)[0]), 1),
        "observation": round(float(np.polyfit(counts, [obs_by[n] for n in RING_CAMERAS], 1)[0]), 1)}
    return out
