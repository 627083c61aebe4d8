"""Renderer cost per VGA frame (`sim_render_ms_vga`): one sim camera's `SimSource.capture`
(the default scene: glove, rings, palm markers, sensor noise; what `camera-agent --source
sim` renders per frame), single-threaded (`cv2.setNumThreads(1)`), median over N_FRAMES
frames of the demo's motion at 20 fps after a warm-up; `sim_render_ms_vga_randomised` is a
randomised scene's render (`sim.scene`: lighting, fabric, blur in linear light, noise, JPEG).
`sim_render_cpu_ms_vga` is the CPU time of the same renders (robust to other load on a
shared machine); `sim_render_cores_demo` is what two cameras rendering live at the demo's
20 fps would take of the cores by that CPU time (the demo renders ahead instead,
`--prerender-frames`)."""

from __future__ import annotations

import os
import time

import cv2
import numpy as np

N_FRAMES = 40
DEMO_FPS = 20.0
T0_NS = 1_800_000_000_000_000_000


def _time(fn, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall-clock and CPU (this thread's) ms per call."""
    for k in range(3):  # warm-up (backgrounds, textures, noise pools)
        fn(k)
    wall, cpu = [], []
    for k in range(n):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn(k)
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time() - c0) * 1e3)
    return np.asarray(wall), np.asarray(cpu)


def bench_sim() -> dict:
    from common.hand_model import load_hand_model
    from common.rig import default_sim_rig_path, load_rig
    from sim.scene import RandomisedScene
    from sim.seeds import TEST_SEEDS
    from sim.source import SimSource

    hand = load_hand_model()
    cam = load_rig(default_sim_rig_path()).cameras["cam0"]
    period_ns = int(round(1e9 / DEMO_FPS))
    src = SimSource(cam, hand, seed=7, fps=DEMO_FPS)
    scene = RandomisedScene(TEST_SEEDS[0], hand)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        t, t_cpu = _time(lambda k: src.capture(T0_NS + k * period_ns), N_FRAMES)
        t_rand, _ = _time(lambda k: scene.render(scene.motion.pose(T0_NS + k * period_ns), cam,
                                              T0_NS + k * period_ns, k), N_FRAMES)
    finally:
        cv2.setNumThreads(threads)
    cpu = float(np.median(t_cpu))
    return {
        "sim_render_ms_vga": float(np.median(t)),
        "sim_render_ms_vga_p90": float(np.percentile(t, 90)),
        "sim_render_cpu_ms_vga": cpu,
        "sim_render_ms_vga_randomised": float(np.median(t_rand)),
        "sim_render_cores_demo": round(2 * DEMO_FPS * cpu / 1e3, 3),
        "sim_cpus": os.cpu_count(),
    }


if __name__ == "__main__":
    print(bench_sim())
