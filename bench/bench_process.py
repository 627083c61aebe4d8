"""`handtrack-process` speed: two rendered VGA videos of 5 s at 30 fps (the sim rig, seed 7),
processed with everything in one process (`--jobs 0`) and with feature extraction and the
MCAP writing in worker processes (`--jobs 1`). Rendering is done once, before timing.
Figures: frame sets (one per instant, both cameras) per second, and the real-time factor
(recorded seconds per processing second; > 1 is faster than real time)."""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

FRAMES = 150
FPS = 30.0
START_NS = 1_800_000_000_000_000_000


def _write_videos(folder: Path) -> None:
    from common.hand_model import load_hand_model
    from common.rig import default_sim_rig_path, load_rig
    from sim.motion import GloveMotion, segment_start_ns
    from sim.source import SimSource

    hand = load_hand_model()
    rig = load_rig(default_sim_rig_path())
    motion = GloveMotion(hand, seed=7)
    t_ns = segment_start_ns(motion, "open", START_NS) + int(round(1e9 / FPS)) * np.arange(FRAMES)
    for cid, cam in rig.cameras.items():
        src = SimSource(cam, hand, seed=7)
        writer = cv2.VideoWriter(str(folder / f"{cid}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), FPS,
                                 (cam.width_px, cam.height_px))
        for t in t_ns:
            writer.write(src.capture(int(t)).image_bgr)
        writer.release()


def bench_process() -> dict:
    from common.rig import default_sim_rig_path
    from services.process import cli

    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        _write_videos(d)
        for jobs in (0, 1):
            mcap = d / f"jobs{jobs}.mcap"
            t0, c0 = time.perf_counter(), time.process_time()
            rc = cli.main(["--rig", str(default_sim_rig_path()), "--camera", f"cam0={d / 'cam0.avi'}",
                           "--camera", f"cam1={d / 'cam1.avi'}", "--out", str(mcap),
                           "--start-ns", str(START_NS), "--no-progress", "--jobs", str(jobs)])
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            assert rc == 0
            summary = json.loads(mcap.with_suffix(".poses.json").read_text())["summary"]
            out[f"process_sets_per_s_jobs{jobs}"] = summary["frame_sets"] / wall
            out[f"process_realtime_factor_jobs{jobs}"] = summary["duration_s"] / wall
            if jobs == 0:  # all the work is in this process
                out["process_cpu_ms_per_set"] = cpu / summary["frame_sets"] * 1e3
    return out
