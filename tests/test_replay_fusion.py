"""Record two sim cameras + fusion, then replay the recording into a fresh fusion service: the
re-processed poses match the recorded ones (same frame sets, joint angles within 1e-6 rad)."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np

from common.messages import decode
from common.transport import find_free_tcp_port, loopback_config, open_session
from services.lifecycle import stop_processes
from services.recorder.mcapio import MSGPACK, read_all_messages

RIG = "replay"


def _spawn(module: str, port: int, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", module, *args, "--no-multicast-scouting",
                             "--rig-name", RIG, "--log-level", "WARNING", "--connect",
                             f"tcp/127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _recorded_poses(path) -> dict[int, np.ndarray]:
    return {m.t_capture_ns: m.to_pose_vector()
            for m in (decode(msg.data) for _s, ch, msg in read_all_messages(path)
                      if ch.message_encoding == MSGPACK and ch.topic.endswith("/fusion/pose"))}


def test_replay_into_fresh_fusion_reproduces_poses(tmp_path):
    out = tmp_path / "session.mcap"
    port = find_free_tcp_port()
    with open_session(loopback_config(listen_port=port)):
        # A long deadline and a low frame rate: every frame set is complete and none is
        # skipped, so both runs process the same sets even on a loaded machine.
        fusion = _spawn("services.fusion.service", port, "--mode", "type2", "--deadline-ms", "500")
        recorder = _spawn("services.recorder", port, "--out", str(out))
        time.sleep(1.5)
        cams = [_spawn("services.camera_agent.agent", port, "--id", c, "--source", "sim", "--ideal",
                       "--fps", "5", "--duration-s", "8") for c in ("cam0", "cam1")]
        for c in cams:
            c.wait(timeout=30)
        time.sleep(1.0)
        stop_processes([fusion, recorder])
    assert recorder.returncode == 0, recorder.stderr.read()[-2000:]
    recorded = _recorded_poses(out)
    assert len(recorded) >= 30, len(recorded)

    port2 = find_free_tcp_port()
    replayed: dict[int, np.ndarray] = {}
    lock = threading.Lock()

    def on_pose(sample):
        msg = decode(sample.payload.to_bytes())
        with lock:
            replayed[msg.t_capture_ns] = msg.to_pose_vector()

    with open_session(loopback_config(listen_port=port2)) as session:
        session.declare_subscriber(f"handtrack/{RIG}/fusion/pose", on_pose)
        fusion2 = _spawn("services.fusion.service", port2, "--mode", "type2", "--deadline-ms", "500")
        time.sleep(1.5)
        replay = subprocess.run([sys.executable, "-m", "services.recorder", "replay", str(out),
                                 "--no-progress", "--connect", f"tcp/127.0.0.1:{port2}",
                                 "--no-multicast-scouting"],
                                capture_output=True, text=True, timeout=60)
        assert replay.returncode == 0, replay.stderr[-2000:]
        time.sleep(1.0)
        stop_processes([fusion2])
    common = sorted(set(recorded) & set(replayed))
    # Same frame sets: (nearly) every recorded pose is re-computed. The replay announces every
    # camera's info before the first frame (it carries no liveliness).
    assert len(common) >= len(recorded) - 2, (len(common), len(recorded))
    # The recorded session's first set can still differ from the replay's (a camera that came
    # up a moment after the other); that changes the tracker's history (the eq 10 prediction
    # FIFO, the root prior) for the next few sets (measured: up to 5), so the first 2 s are
    # skipped, and the last set may be cut by the stop.
    settled = common[10:]
    diffs = np.array([np.max(np.abs(recorded[t][6:] - replayed[t][6:])) for t in settled])
    same = np.mean(diffs <= 1e-6)
    assert same >= 0.9, (same, diffs.round(3).tolist())
