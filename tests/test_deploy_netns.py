"""Hosts apart: router, two sim cameras and fusion in separate Linux network namespaces.

Each camera and the fusion host reach the router over their own veth pair (10.200.X.0/24,
addresses only inside namespaces this test creates). Cutting one camera's link for ~2 s
must leave fusion running on the other camera and take the cut one back afterwards.
Needs root and iproute2; skipped otherwise.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.lifecycle import stop_processes

RIG = "nstest"
REPO = Path(__file__).resolve().parents[1]
PORT = 7447
TAG = f"ht{os.getpid()}"
NS_ROUTER = f"{TAG}-router"
# host -> (namespace, subnet number, veth on the host side, veth on the router side)
HOSTS = {
    name: (f"{TAG}-{name}", i, f"v{os.getpid()}{name[0]}{i}", f"v{os.getpid()}{name[0]}{i}r")
    for i, name in enumerate(("cam0", "cam1", "fusion"), start=1)
}

# Prints one JSON line {"t": monotonic, "cams": [...]} per fusion pose.
SUBSCRIBER = """
import json, sys, threading, time
import zenoh
from common.messages import decode
from common.transport import loopback_config, open_session
conf = loopback_config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
def on_pose(sample):
    msg = decode(sample.payload.to_bytes())
    print(json.dumps({"t": time.monotonic(), "cams": list(msg.cameras_used)}), flush=True)
with open_session(conf) as session:
    session.declare_subscriber(sys.argv[2], on_pose)
    print("ready", flush=True)
    sys.stdin.read()
"""


def _can_make_namespaces() -> str | None:
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "iproute2 (`ip`) is not installed"
    probe = f"{TAG}-probe"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"cannot create a network namespace: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


_SKIP = _can_make_namespaces()
pytestmark = pytest.mark.skipif(_SKIP is not None, reason=_SKIP or "")


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


def _router_ip(i: int) -> str:
    return f"10.200.{i}.1"


@pytest.fixture
def netns():
    """The namespaces and links; everything is deleted afterwards, even on failure."""
    made: list[str] = []
    try:
        for ns in [NS_ROUTER, *(h[0] for h in HOSTS.values())]:
            _ip("netns", "add", ns)
            made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        for ns, i, dev, dev_r in HOSTS.values():
            _ip("link", "add", dev, "netns", ns, "type", "veth", "peer", "name", dev_r, "netns", NS_ROUTER)
            _ip("-n", ns, "addr", "add", f"10.200.{i}.2/24", "dev", dev)
            _ip("-n", NS_ROUTER, "addr", "add", f"{_router_ip(i)}/24", "dev", dev_r)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", NS_ROUTER, "link", "set", dev_r, "up")
        yield
    finally:
        for ns in reversed(made):  # deleting a namespace deletes its veth ends too
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def _in_ns(ns: str, *argv: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *argv], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _client_args(host: str) -> list[str]:
    i = HOSTS[host][1]
    return ["--zenoh-mode", "client", "--connect", f"tcp/{_router_ip(i)}:{PORT}",
            "--rig-name", RIG, "--no-multicast-scouting", "--log-level", "WARNING"]


class Poses:
    """Reads the subscriber's JSON lines on a thread."""

    def __init__(self, proc: subprocess.Popen):
        self.lock = threading.Lock()
        self.items: list[tuple[float, frozenset[str]]] = []
        self.ready = threading.Event()
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            if line.startswith("ready"):
                self.ready.set()
                continue
            try:
                d = json.loads(line)
            except ValueError:
                continue
            with self.lock:
                self.items.append((d["t"], frozenset(d["cams"])))

    def between(self, t0: float, t1: float) -> list[frozenset[str]]:
        with self.lock:
            return [c for t, c in self.items if t0 <= t < t1]


def _wait_for(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.1)
    return False


def _feature_seqs(path) -> tuple[dict[str, list[int]], dict[str, list[int]]]:
    from common.messages import decode
    from services.recorder.mcapio import MSGPACK, read_all_messages

    seqs: dict[str, list[int]] = {}
    received_ns: dict[str, list[int]] = {}
    for _s, ch, msg in read_all_messages(path):
        if ch.message_encoding == MSGPACK and ch.topic.endswith("/features"):
            m = decode(msg.data)
            seqs.setdefault(m.cam_id, []).append(m.seq)
            received_ns.setdefault(m.cam_id, []).append(msg.log_time)
    return seqs, received_ns


def test_fusion_survives_a_cut_camera_link_and_takes_it_back(netns, tmp_path):
    both = frozenset({"cam0", "cam1"})
    recording = tmp_path / "netns.mcap"
    procs: list[subprocess.Popen] = []
    sub = None
    try:
        procs.append(_in_ns(NS_ROUTER, "-m", "services.router", "--listen", f"tcp/0.0.0.0:{PORT}",
                            "--no-multicast-scouting", "--log-level", "WARNING"))
        time.sleep(1.0)
        fusion_ns = HOSTS["fusion"][0]
        procs.append(_in_ns(fusion_ns, "-m", "services.fusion.service", "--mode", "type2",
                            "--deadline-ms", "60", *_client_args("fusion")))
        recorder = _in_ns(fusion_ns, "-m", "services.recorder", "--out", str(recording),
                          *_client_args("fusion"))
        procs.append(recorder)
        sub = _in_ns(fusion_ns, "-c", SUBSCRIBER, f"tcp/{_router_ip(HOSTS['fusion'][1])}:{PORT}",
                     f"handtrack/{RIG}/fusion/pose", stdin=subprocess.PIPE)
        procs.append(sub)
        poses = Poses(sub)
        assert poses.ready.wait(10.0), "the subscriber did not connect"
        for cam in ("cam0", "cam1"):
            procs.append(_in_ns(HOSTS[cam][0], "-m", "services.camera_agent.agent", "--id", cam,
                                "--source", "sim", "--ideal", "--fps", "10", *_client_args(cam)))

        # Both cameras fused (cameras across three namespaces, through the router).
        t_start = time.monotonic()
        assert _wait_for(lambda: len([c for c in poses.between(t_start, 1e18) if c == both]) >= 10, 20.0), \
            f"no poses from both cameras: {poses.between(t_start, 1e18)[-10:]}"

        # Cut cam1's link on the router side for 2 s.
        dev_r = HOSTS["cam1"][3]
        _ip("-n", NS_ROUTER, "link", "set", dev_r, "down")
        t_cut = time.monotonic()
        time.sleep(2.0)
        _ip("-n", NS_ROUTER, "link", "set", dev_r, "up")
        t_up = time.monotonic()

        during = poses.between(t_cut + 0.5, t_up)
        assert len(during) >= 5, f"fusion stopped while cam1 was cut: {len(during)} poses"
        assert all(c == frozenset({"cam0"}) for c in during), set(during)

        # TCP retransmits after the link is back (exponential backoff: up to a few seconds).
        assert _wait_for(lambda: len([c for c in poses.between(t_up, 1e18) if c == both]) >= 5, 12.0), \
            f"cam1 was not taken back: {poses.between(t_up, 1e18)[-10:]}"
    finally:
        if sub is not None and sub.stdin is not None and not sub.stdin.closed:
            sub.stdin.close()
        codes = stop_processes(procs)  # 15 s each: a clean exit after SIGTERM, in the full suite too
    bad = {" ".join(p.args[3:4] + p.args[5:7]): (codes[p.pid], p.stderr.read()[-1000:]) for p in procs
           if codes[p.pid] not in (0, -15)}
    assert not bad, bad
    # The recording shows cam1's gap and nothing else lost: cam0's features are complete
    # and arrive steadily; cam1's arrive with a gap of about the cut (TCP may deliver the
    # frames sent meanwhile late rather than lose them) and miss at most one run of frames.
    seqs, received_ns = _feature_seqs(recording)
    gap_s = {c: max(np.diff(sorted(t))) / 1e9 for c, t in received_ns.items()}
    assert gap_s["cam1"] >= 1.5 and gap_s["cam0"] < 1.0, gap_s
    cam0 = sorted(seqs["cam0"])
    assert cam0 == list(range(cam0[0], cam0[-1] + 1)), "cam0 lost frames"
    cam1 = sorted(seqs["cam1"])
    missing = sorted(set(range(cam1[0], cam1[-1] + 1)) - set(cam1))
    print(f"cam1 frames missing in the recording: {len(missing)} (cut 2 s at 10 fps)")
    assert len(missing) <= 10 * 12, f"cam1 lost more than the cut: {len(missing)} frames"
    assert missing == list(range(missing[0], missing[-1] + 1)) if missing else True, missing
