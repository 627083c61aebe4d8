"""Faults on real processes: garbage on the rig's keys, a fusion restart, a killed recorder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

from common.messages import decode
from common.transport import find_free_tcp_port, loopback_config, open_session
from services.lifecycle import stop_processes

RIG = "faults"


def _spawn(module: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", module, *args, "--no-multicast-scouting",
                             "--rig-name", RIG, "--log-level", "WARNING"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _recorder_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.recorder", *args], capture_output=True,
                          text=True, timeout=60)


class Poses:
    def __init__(self):
        self.lock = threading.Lock()
        self.items: list[tuple[float, object]] = []
        self.status = None

    def __call__(self, sample):
        key = str(sample.key_expr)
        try:
            msg = decode(sample.payload.to_bytes())
        except ValueError:
            return
        with self.lock:
            if key.endswith("fusion/pose"):
                self.items.append((time.monotonic(), msg))
            elif key.endswith("fusion/status"):
                self.status = msg

    def since(self, t0: float) -> list:
        with self.lock:
            return [m for t, m in self.items if t >= t0]


def test_garbage_fusion_restart_and_killed_recorder(tmp_path):
    port = find_free_tcp_port()
    out = tmp_path / "faults.mcap"
    # This process is the hub: a peer every service connects to.
    with open_session(loopback_config(listen_port=port)) as session:
        poses = Poses()
        session.declare_subscriber(f"handtrack/{RIG}/fusion/**", poses)
        connect = ("--connect", f"tcp/127.0.0.1:{port}")
        fusion = _spawn("services.fusion.service", "--mode", "type2", *connect)
        recorder = _spawn("services.recorder", "--out", str(out), *connect)
        time.sleep(1.0)
        cams = [_spawn("services.camera_agent.agent", "--id", c, "--source", "sim", "--ideal", "--fps", "15",
                       *connect) for c in ("cam0", "cam1")]
        procs = [fusion, recorder, *cams]
        try:
            time.sleep(4.0)
            assert len(poses.since(0)) > 20
            # Garbage on every kind of key the services subscribe to.
            junk = [b"", b"\xc1", b"not msgpack at all", os.urandom(64), b"\x81\xa1v\x63",
                    b"\x82\xa1v\x01\xa4type\xa8features"]
            t_junk = time.monotonic()
            for _ in range(10):
                for key in ("cam/cam0/features", "cam/cam1/info", "cam/cam0/frame", "reference/pose",
                            "cam/bogus/features"):
                    for payload in junk:
                        session.put(f"handtrack/{RIG}/{key}", payload)
                time.sleep(0.05)
            time.sleep(3.0)
            for p in procs:
                assert p.poll() is None, f"{p.args} died: {p.stderr.read()[-2000:]}"
            assert len(poses.since(t_junk + 1.0)) > 15, "fusion goes on publishing through the garbage"
            status = poses.status
            drops = {k: v for k, v in status.counters.items() if k.startswith("drop.")}
            assert sum(drops.values()) >= 100, drops
            # Fusion restarted: it re-initialises and tracks again.
            fusion.kill()
            fusion.wait(timeout=5)
            fusion2 = _spawn("services.fusion.service", "--mode", "type2", *connect)
            procs.append(fusion2)
            t_restart = time.monotonic()
            time.sleep(6.0)
            after = [m for m in poses.since(t_restart) if m.status == "tracking"]
            assert len(after) > 20, f"tracking poses after the restart: {len(after)}"
            # The recorder killed mid-run: recover keeps all but the last second.
            recorder.kill()
            recorder.wait(timeout=5)
        finally:
            stop_processes(procs)
    info = _recorder_cli("info", str(out))
    assert info.returncode != 0 and "recover" in (info.stdout + info.stderr)
    fixed = tmp_path / "fixed.mcap"
    rec = _recorder_cli("recover", str(out), str(fixed))
    assert rec.returncode == 0, rec.stderr
    summary = _recorder_cli("info", "--json", str(fixed))
    assert summary.returncode == 0, summary.stderr
    data = json.loads(summary.stdout)
    text = json.dumps(data)
    assert "handtrack/faults/cam/cam0/features" in text and "handtrack/faults/fusion/pose" in text
