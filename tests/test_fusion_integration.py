"""Fusion over real Zenoh on loopback, fed by two sim camera agents as separate processes."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np

from common.messages import decode
from common.transport import find_free_tcp_port, loopback_config, open_session
from services.lifecycle import stop_processes

RIG = "ftest"


def _spawn(module: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", module, *args, "--no-multicast-scouting",
                             "--rig-name", RIG, "--log-level", "WARNING"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _camera(cam_id: str, port: int, *extra: str) -> subprocess.Popen:
    return _spawn("services.camera_agent.agent", "--id", cam_id, "--source", "sim",
                  "--connect", f"tcp/127.0.0.1:{port}", *extra)


class Collector:
    def __init__(self):
        self.lock = threading.Lock()
        self.poses: list = []
        self.refs: dict[int, np.ndarray] = {}
        self.status = None

    def __call__(self, sample):
        msg = decode(sample.payload.to_bytes())
        key = str(sample.key_expr)
        with self.lock:
            if key.endswith("fusion/pose"):
                self.poses.append((time.monotonic(), msg))
            elif key.endswith("reference/pose"):
                self.refs[msg.t_capture_ns] = msg.pose
            elif key.endswith("fusion/status"):
                self.status = msg

    def since(self, t0: float) -> list:
        with self.lock:
            return [m for t, m in self.poses if t >= t0]




def _finger_median(poses, refs) -> tuple[float, int]:
    errs = [np.abs(m.to_pose_vector()[6:] - refs[m.t_capture_ns][6:])
            for m in poses if m.status != "lost" and m.t_capture_ns in refs]
    return (float(np.median(errs)) if errs else float("nan")), len(errs)


def test_type2_fusion_tracks_and_survives_a_killed_camera():
    port = find_free_tcp_port()
    fusion = _spawn("services.fusion.service", "--mode", "type2", "--listen", f"tcp/127.0.0.1:{port}",
                    "--deadline-ms", "60")
    time.sleep(1.0)
    cams = {c: _camera(c, port, "--ideal", "--fps", "15") for c in ("cam0", "cam1")}
    procs = [fusion, *cams.values()]
    collector = Collector()
    try:
        with open_session(loopback_config(connect_ports=[port])) as session:
            session.declare_subscriber(f"handtrack/{RIG}/**", collector)
            time.sleep(8.0)
            both = [m for m in collector.since(0) if set(m.cameras_used) == {"cam0", "cam1"}]
            assert len(both) > 40, f"poses from both cameras: {len(both)}"
            median, n = _finger_median(both, collector.refs)
            assert n > 40 and median <= 0.15, (median, n)
            # SIGKILL one camera: fusion goes on with the other within the frame-set deadline.
            cams["cam1"].kill()
            cams["cam1"].wait(timeout=5)
            t_kill = time.monotonic()
            time.sleep(4.0)
            after = collector.since(t_kill + 1.5)
            assert len(after) > 20, f"poses after the kill: {len(after)}"
            assert all(m.cameras_used == ("cam0",) for m in after), {m.cameras_used for m in after}
            cam1_state = collector.status.cameras.get("cam1", "") if collector.status else ""
            assert cam1_state.startswith("down"), cam1_state
            # The camera comes back and is taken back.
            cams["cam1"] = _camera("cam1", port, "--ideal", "--fps", "15")
            procs.append(cams["cam1"])
            t_back = time.monotonic()
            time.sleep(5.0)
            back = [m for m in collector.since(t_back + 2.5) if set(m.cameras_used) == {"cam0", "cam1"}]
            assert len(back) > 10, f"poses with the restarted camera: {len(back)}"
    finally:
        stop_processes(procs)
    assert fusion.returncode == 0, fusion.stderr.read()[-2000:]
