"""Camera-model throughput: distorted projection of 100,000 points."""

from __future__ import annotations

import time

import numpy as np

from common.camera import CameraModel

N_POINTS = 100_000
REPEATS = 7


def bench_camera() -> dict:
    """Median throughput of `CameraModel.project` over REPEATS runs (well under 1 s)."""
    cam = CameraModel.from_intrinsics(
        "bench", 640, 480, 600.0, 600.0, 320.0, 240.0, dist=(-0.05, 0.01, 0.0, 0.0, 0.0)
    )
    rng = np.random.default_rng(0)
    points_cam = rng.uniform((-0.3, -0.3, 0.4), (0.3, 0.3, 1.0), size=(N_POINTS, 3))
    cam.project(points_cam)  # warm-up
    times_s = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        cam.project(points_cam)
        times_s.append(time.perf_counter() - t0)
    return {"project_points_per_s": N_POINTS / float(np.median(times_s))}


if __name__ == "__main__":
    print(bench_camera())
