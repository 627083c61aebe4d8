"""Capture-to-pose latency: two sim cameras at 30 fps -> type2 fusion -> a subscriber in this
process, over Zenoh on loopback. The agents replay pre-rendered frames with fresh stamps, so
the figure covers the camera-agent processing path (features + JPEG + publish), sync,
fusion and transport, not the renderer. The frames are the first 3 s of the evaluation
sequence (one camera sees the palm marker, then both), the same in every run."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np

from common.messages import decode
from common.transport import find_free_tcp_port, loopback_config, open_session
from services.lifecycle import stop_processes

RIG = "bench"
WARMUP_S = 6.0
MEASURE_S = 10.0


def _spawn(module: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", module, *args, "--no-multicast-scouting",
                             "--rig-name", RIG, "--log-level", "WARNING"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def bench_e2e() -> dict:
    port = find_free_tcp_port()
    procs = [_spawn("services.fusion.service", "--mode", "type2", "--listen", f"tcp/127.0.0.1:{port}")]
    time.sleep(1.0)
    for cam in ("cam0", "cam1"):
        procs.append(_spawn("services.camera_agent.agent", "--id", cam, "--source", "sim", "--fps", "30",
                            "--prerender-frames", "90", "--connect", f"tcp/127.0.0.1:{port}"))
    lock = threading.Lock()
    latencies_ms: list[float] = []
    measuring = threading.Event()
    two_cams = [0, 0]

    def on_pose(sample):
        t_rx = time.time_ns()
        if not measuring.is_set():
            return
        msg = decode(sample.payload.to_bytes())
        with lock:
            latencies_ms.append((t_rx - msg.t_capture_ns) / 1e6)
            two_cams[0] += 1
            two_cams[1] += len(msg.cameras_used) == 2

    try:
        with open_session(loopback_config(connect_ports=[port])) as session:
            session.declare_subscriber(f"handtrack/{RIG}/fusion/pose", on_pose)
            time.sleep(WARMUP_S)
            measuring.set()
            time.sleep(MEASURE_S)
            measuring.clear()
    finally:
        stop_processes(procs)
    lat = np.array(latencies_ms)
    if len(lat) == 0:
        raise RuntimeError("no poses arrived: is the feature extractor installed and the agents running?")
    return {
        "e2e_ms_p50": round(float(np.percentile(lat, 50)), 2),
        "e2e_ms_p99": round(float(np.percentile(lat, 99)), 2),
        "e2e_poses_per_s": round(len(lat) / MEASURE_S, 1),
        "e2e_share_two_cameras": round(two_cams[1] / max(two_cams[0], 1), 3),
    }


if __name__ == "__main__":
    print(bench_e2e())
    sys.exit(0)
