"""Two sim camera agents as real processes over real Zenoh on loopback; an independent
subscriber decodes their messages with plain msgpack, following docs/protocol.md only."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import cv2
import msgpack
import numpy as np
import pytest
import zenoh

from common.transport import find_free_tcp_port
from services.lifecycle import stop_processes


def _agent(cam_id: str, port: int, *extra: str, listen: bool) -> subprocess.Popen:
    endpoint = ["--listen" if listen else "--connect", f"tcp/127.0.0.1:{port}"]
    cmd = [sys.executable, "-m", "services.camera_agent.agent", "--id", cam_id, "--source", "sim",
           "--no-multicast-scouting", "--rig-name", "itest", "--log-level", "WARNING", *endpoint, *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _array(obj) -> np.ndarray:
    """Array encoding of docs/protocol.md: raw little-endian bytes with dtype and shape."""
    return np.frombuffer(obj["data"], dtype=np.dtype(obj["dtype"])).reshape(obj["shape"])


def _collect(port: int, seconds: float) -> dict[str, list[dict]]:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    got: dict[str, list[dict]] = {}
    with zenoh.open(conf) as session:
        def on_sample(sample):
            got.setdefault(str(sample.key_expr), []).append(msgpack.unpackb(sample.payload.to_bytes()))

        session.declare_subscriber("handtrack/itest/**", on_sample)
        time.sleep(seconds)
    return got




@pytest.mark.parametrize("mode", ["ideal", "rendered"])
def test_two_sim_agents_publish_equal_stamps(mode):
    if mode == "rendered" and not os.path.exists(
            os.path.join(os.path.dirname(__file__), "..", "services", "camera_agent", "features.py")):
        pytest.skip("feature extractor not built yet")
    port = find_free_tcp_port()
    extra = ("--ideal",) if mode == "ideal" else ("--fps", "10")
    procs = [_agent("cam0", port, *extra, listen=True)]
    time.sleep(0.5)
    procs.append(_agent("cam1", port, *extra, listen=False))
    try:
        got = _collect(port, seconds=6.0)
    finally:
        stop_processes(procs)
    for p in procs:
        assert p.returncode == 0, p.stderr.read()
    feats = {c: got.get(f"handtrack/itest/cam/{c}/features", []) for c in ("cam0", "cam1")}
    assert len(feats["cam0"]) >= 10 and len(feats["cam1"]) >= 10, {k: len(v) for k, v in got.items()}
    for c, msgs in feats.items():
        for m in msgs:
            assert m["v"] == 1 and m["type"] == "features" and m["cam_id"] == c
            assert isinstance(m["t_capture_ns"], int)
            for marker in m["markers"]:
                assert _array(marker["corners_px"]).shape == (4, 2)
            for tip in m["fingertips"]:
                probs = _array(tip["class_probs"])
                assert probs.shape == (5,) and abs(probs.sum() - 1) < 1e-3
    # The same instants from both cameras: equal stamps, since sim agents stamp wall-clock slots.
    stamps = [{m["t_capture_ns"] for m in feats[c]} for c in ("cam0", "cam1")]
    common = stamps[0] & stamps[1]
    assert len(common) >= 0.8 * min(len(s) for s in stamps), (len(common), [len(s) for s in stamps])
    infos = got.get("handtrack/itest/cam/cam1/info", [])
    assert infos and _array(infos[0]["K"]).shape == (3, 3) and infos[0]["width_px"] == 640
    assert got.get("handtrack/itest/reference/pose"), "the rig's first sim camera publishes the reference"
    ref = got["handtrack/itest/reference/pose"][0]
    assert _array(ref["pose"]).shape == (26,)
    if mode == "rendered":
        frames = got.get("handtrack/itest/cam/cam0/frame", [])
        assert frames
        image = cv2.imdecode(np.frombuffer(frames[0]["data"], np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (480, 640, 3)
        with_marker = [m for m in feats["cam0"] + feats["cam1"] if m["markers"]]
        assert with_marker, "the palm marker is detected in some rendered frames"
    else:
        assert not got.get("handtrack/itest/cam/cam0/frame"), "ideal mode publishes no images"
