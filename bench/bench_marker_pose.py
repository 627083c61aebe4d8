"""Timing of common.marker_pose.marker_poses (N-vector solution + LM refinement).

`python -m bench.bench_marker_pose` prints the result as JSON; runs in well under 5 s.
"""

from __future__ import annotations

import json
import time

import numpy as np

from common.geometry import make_transform, rot_x, rot_z, transform_points
from common.marker_pose import marker_object_points, marker_poses

_SIDE_M = 0.030
_FOCAL_PX = 600.0
_NOISE_PX = 0.3


def _random_corners_norm(n: int, rng: np.random.Generator) -> np.ndarray:
    """Normalised corners (n, 4, 2) of tilted markers 0.3-1.0 m ahead, with pixel noise."""
    tilt_rad = np.deg2rad(rng.uniform(0.0, 60.0, n))
    rot = np.diag([1.0, -1.0, -1.0]) @ rot_z(rng.uniform(0, 2 * np.pi, n)) @ rot_x(tilt_rad)
    t_m = np.stack([rng.uniform(-0.1, 0.1, n), rng.uniform(-0.08, 0.08, n)], -1)
    t_m = np.concatenate([t_m, rng.uniform(0.3, 1.0, (n, 1))], -1)
    p = transform_points(make_transform(rot, t_m), marker_object_points(_SIDE_M))
    corners = p[..., :2] / p[..., 2:]
    return corners + rng.normal(0.0, _NOISE_PX / _FOCAL_PX, corners.shape)


def bench_marker_pose() -> dict:
    """Median time of marker_poses (refine=True) for one marker and per marker in a batch."""
    rng = np.random.default_rng(0)
    singles = _random_corners_norm(64, rng)
    batch = _random_corners_norm(1000, rng)
    marker_poses(singles[:1], _SIDE_M)  # warm-up
    marker_poses(batch, _SIDE_M)

    single_ns = []
    deadline = time.perf_counter() + 1.5
    while len(single_ns) < 300 and (len(single_ns) < 20 or time.perf_counter() < deadline):
        corners = singles[len(single_ns) % len(singles)][None]
        t0 = time.perf_counter_ns()
        marker_poses(corners, _SIDE_M)
        single_ns.append(time.perf_counter_ns() - t0)

    batch_ns = []
    deadline = time.perf_counter() + 1.5
    while len(batch_ns) < 15 and (len(batch_ns) < 3 or time.perf_counter() < deadline):
        t0 = time.perf_counter_ns()
        marker_poses(batch, _SIDE_M)
        batch_ns.append(time.perf_counter_ns() - t0)

    return {
        "marker_pose_us": float(np.median(single_ns)) / 1e3,
        "marker_pose_batch_us_per_marker": float(np.median(batch_ns)) / 1e3 / len(batch),
    }


if __name__ == "__main__":
    print(json.dumps(bench_marker_pose(), indent=2))
