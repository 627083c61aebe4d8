"""Hand-model throughput: batched forward kinematics, finger error-model IK, thumb table IK.

Plain numpy on the calling thread; nothing global is changed (no thread-count variables are
set). The numbers are for one core: FK and IK are element-wise numpy work plus tiny (3x3 /
4x4) matrix products, which BLAS threading does not speed up.
"""

from __future__ import annotations

import time

import numpy as np

from common.hand_model import load_hand_model
from common.ik import FingerIK, ThumbIK
from common.kinematics import POINT_RING, chain_points, forward_kinematics

N_FK = 10_000
N_FINGER_IK = 10_000
N_THUMB_IK = 1_000
REPEATS = 7
INDEX, THUMB = 1, 0


def _median_s(fn, repeats: int = REPEATS) -> float:
    fn()  # warm-up
    times_s = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times_s.append(time.perf_counter() - t0)
    return float(np.median(times_s))


def _ring(hand, finger, angles):
    return chain_points(angles, hand.base2root[finger], hand.link_lengths_m[finger],
                        hand.ring_offsets_m[finger])[..., POINT_RING, :]


def bench_kinematics() -> dict:
    """Median throughputs over REPEATS runs (a few seconds in all):

    fk_postures_per_s: `forward_kinematics` on a batch of N_FK random 26-DOF poses.
    finger_ik_per_s: `FingerIK.solve` on N_FINGER_IK index-finger ring-marker targets.
    thumb_ik_per_s: `ThumbIK.solve` (table lookup + refinement) on N_THUMB_IK targets.
    """
    hand = load_hand_model()
    rng = np.random.default_rng(0)
    lo, hi = hand.limits_rad[..., 0], hand.limits_rad[..., 1]

    poses = np.zeros((N_FK, 26))
    poses[:, 0:3] = rng.uniform(-0.3, 0.3, (N_FK, 3))
    poses[:, 3:6] = rng.uniform(-1.0, 1.0, (N_FK, 3))
    poses[:, 6:] = rng.uniform(lo, hi, (N_FK, 5, 4)).reshape(N_FK, 20)
    fk_s = _median_s(lambda: forward_kinematics(poses, hand))

    finger_ik = FingerIK(hand)
    lim = hand.limits_rad[INDEX].copy()
    lim[2, 1] = min(lim[2, 1], lim[3, 1] / hand.dip_over_pip)  # DIP = k PIP stays in its limits
    a = rng.uniform(lim[:, 0], lim[:, 1], (N_FINGER_IK, 4))
    a[:, 3] = hand.dip_over_pip * a[:, 2]
    finger_targets = _ring(hand, INDEX, a)
    finger_s = _median_s(lambda: finger_ik.solve(INDEX, finger_targets))

    thumb_ik = ThumbIK(hand)  # builds the 0.1 rad table once, outside the timing
    lim = hand.limits_rad[THUMB]
    thumb_targets = _ring(hand, THUMB, rng.uniform(lim[:, 0], lim[:, 1], (N_THUMB_IK, 4)))
    thumb_s = _median_s(lambda: thumb_ik.solve(thumb_targets))

    return {
        "fk_postures_per_s": N_FK / fk_s,
        "finger_ik_per_s": N_FINGER_IK / finger_s,
        "thumb_ik_per_s": N_THUMB_IK / thumb_s,
    }


if __name__ == "__main__":
    t0 = time.perf_counter()
    print(bench_kinematics())
    print(f"total {time.perf_counter() - t0:.1f} s")
