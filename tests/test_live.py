"""handtrack-live in a running session, and the replay of that session's recording.

A demo-like session on loopback Zenoh (two rendered sim cameras at 10 fps, fusion-service
type2, the recorder and handtrack-live, all separate processes, rig `demo`) is watched by
Foxglove WebSocket clients (the `websockets` package): every channel of the shipped layout
arrives, decoded with the advertised schemas, and equals what the recorder wrote for the
same capture times; a deliberately slow viewer does not slow the pose stream. The
recording is then replayed into a fresh fusion and recorder started without --rig-name:
the replay finds them (rig `default`), and the new recording lies on one timeline.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from foxglove_ws import FoxgloveClient
from google.protobuf.json_format import MessageToDict
from mcap.reader import make_reader
from mcap_checks import decode_protobuf, read_messages

from common.messages import decode
from common.transport import find_free_tcp_port, loopback_config, open_session
from services.lifecycle import stop_processes
from services.recorder.mcapio import MSGPACK, read_all_messages

RIG = "demo"
ROOT = Path(__file__).resolve().parents[1]
FPS = 10  # rendered frames: both agents, fusion, recorder and live fit on 2 loaded cores
PHASE_S = 2.0  # each measuring window (without, with, then again without a slow viewer)
SLOW_DELAY_S = 0.05  # the slow viewer reads one message per 50 ms (~20 msg/s of ~150 offered)
LAYOUT = ROOT / "deploy" / "foxglove" / "handtrack-layout.json"


def _spawn(module: str, port: int, *args: str, rig: str | None = RIG) -> subprocess.Popen:
    rig_args = ["--rig-name", rig] if rig else []
    return subprocess.Popen([sys.executable, "-m", module, *args, "--no-multicast-scouting", *rig_args,
                             "--log-level", "WARNING", "--connect", f"tcp/127.0.0.1:{port}"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _connect(url: str, timeout_s: float = 15.0, **kw) -> FoxgloveClient:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return FoxgloveClient(url, **kw)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def layout_topics() -> set[str]:
    """Every topic the shipped layout shows (images, annotations, calibration, 3D, plots, raw)."""
    panels = json.loads(LAYOUT.read_text())["configById"]
    topics = set()
    for key, cfg in panels.items():
        if key.startswith("Image!"):
            mode = cfg["imageMode"]
            topics |= {mode["imageTopic"], mode["calibrationTopic"], *mode["annotations"]}
        elif key.startswith("3D!"):
            topics |= set(cfg["topics"])
        elif key.startswith("Plot!"):
            topics |= {p["value"].split(".")[0] for p in cfg["paths"]}
        elif key.startswith("RawMessages!"):
            topics.add(cfg["topicPath"])
    # gesture-service's topics: not in this session (no gesture-service); tests/test_gesture.py
    return {t for t in topics if not t.startswith("/gesture/")}


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("live")
    out = tmp / "session.mcap"
    port, ws_port = find_free_tcp_port(), find_free_tcp_port()
    poses: list[int] = []  # t_capture_ns of fusion/pose
    with open_session(loopback_config(listen_port=port)) as zs:
        zs.declare_subscriber(f"handtrack/{RIG}/fusion/pose",
                              lambda s: poses.append(decode(s.payload.to_bytes()).t_capture_ns))
        procs = [_spawn("services.fusion.service", port, "--mode", "type2"),
                 _spawn("services.recorder", port, "--out", str(out)),
                 _spawn("services.live", port, "--port", str(ws_port))]
        fast = _connect(f"ws://127.0.0.1:{ws_port}")
        time.sleep(0.5)
        cams = [_spawn("services.camera_agent.agent", port, "--id", c, "--source", "sim", "--fps", str(FPS))
                for c in ("cam0", "cam1")]
        try:
            wanted = layout_topics() - {"/recorder/stats"}
            assert fast.wait_topics(wanted, timeout_s=20), sorted(fast.channels)
            fast.subscribe(sorted(fast.channels))
            n0 = len(poses)
            deadline = time.monotonic() + 20
            while len(poses) < n0 + 2 * FPS and time.monotonic() < deadline:  # past the start-up
                time.sleep(0.05)
            t1 = time.time_ns()
            time.sleep(PHASE_S)
            slow = _connect(f"ws://127.0.0.1:{ws_port}", delay_s=SLOW_DELAY_S, keep_data=False)
            assert slow.wait_topics(["/cam0/image", "/cam1/image", "/hand/skeleton"])
            slow.subscribe(sorted(slow.channels))
            time.sleep(0.5)
            t2 = time.time_ns()
            time.sleep(PHASE_S)
            t3 = time.time_ns()
            slow.close()
            time.sleep(0.2)
            t4 = time.time_ns()
            time.sleep(PHASE_S)
            t5 = time.time_ns()
            stop_processes(cams)
            time.sleep(1.0)
        finally:
            stop_processes([*cams, *procs])
            fast.close()
    for p in procs:
        assert p.returncode == 0, p.stderr.read()[-2000:]
    pose_t = np.array(poses)
    return {"path": out, "fast": fast, "slow": slow, "poses": pose_t,
            "windows": ((t1, t1 + int(PHASE_S * 1e9)), (t2, t3), (t4, t5))}


def test_the_live_client_gets_every_layout_channel_with_the_recordings_schemas_and_messages(session):
    fast: FoxgloveClient = session["fast"]
    assert fast.subprotocol == "foxglove.sdk.v1"  # foxglove.websocket.v1 under the SDK's name
    got = Counter(r.topic for r in fast.received)
    missing = {t for t in layout_topics() - {"/recorder/stats"} if got[t] == 0}
    assert not missing, (missing, got)
    with open(session["path"], "rb") as f:
        summary = make_reader(f).get_summary()
    file_schemas = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
    for topic, ch in fast.channels.items():  # the same encoding and schema as the file
        if topic == "/live/stats":
            continue
        fs = file_schemas[topic]
        assert (ch.schema_name, ch.schema_encoding, ch.schema) == (fs.name, fs.encoding, fs.data), topic
    panels = json.loads(LAYOUT.read_text())["configById"]
    for path in [p["value"] for k, v in panels.items() if k.startswith("Plot!") for p in v["paths"]]:
        topic, *fields = path.split(".")  # every plotted field is in the advertised JSON schema
        if topic.startswith("/gesture/"):
            continue
        node = json.loads(fast.channels[topic].schema) if topic in fast.channels else None
        if topic == "/recorder/stats":  # the recorder's own counters: only in the file
            node = json.loads(file_schemas[topic].data)
        for name in fields:
            node = node["properties"][name]
        assert "number" in node["type"] or node["type"] == "integer", path
    messages = read_messages(session["path"])
    recorded = decode_protobuf(messages)
    recorded_json = {(ch.topic, m.log_time): json.loads(m.data) for _s, ch, m in messages
                     if ch.message_encoding == "json"}
    recorded_bytes: dict[tuple[str, int], list[bytes]] = {}
    for _s, ch, m in messages:
        recorded_bytes.setdefault((ch.topic, m.log_time), []).append(bytes(m.data))
    compared = Counter()
    for topic in ("/cam0/image", "/cam1/image", "/hand/skeleton"):
        by_time: dict[int, list] = {}
        for t, msg in recorded[topic]:
            by_time.setdefault(t, []).append(msg)
        for i, r in enumerate(fast.messages(topic)):
            assert r.data in recorded_bytes[(topic, r.log_time_ns)], (topic, r.log_time_ns)  # byte for byte
            if i % 5 == 0:  # decoded with the advertised schema, equal to the file's decoded with its own
                live = MessageToDict(fast.decode(r))
                assert live in [MessageToDict(m) for m in by_time[r.log_time_ns]], (topic, r.log_time_ns)
            compared[topic] += 1
    for r in fast.messages("/hand/joints"):
        assert fast.decode(r) == recorded_json[("/hand/joints", r.log_time_ns)]
        compared["/hand/joints"] += 1
    least = 2 * PHASE_S * FPS * 0.8  # messages over both windows, allowing for a loaded machine
    assert all(compared[t] >= least for t in ("/cam0/image", "/hand/skeleton", "/hand/joints")), compared
    image = fast.decode(fast.messages("/cam0/image")[-1])
    assert image.format == "jpeg" and image.data[:2] == b"\xff\xd8"


def test_pose_to_viewer_latency_on_loopback(session):
    fast: FoxgloveClient = session["fast"]
    lat_ms = []
    for r in fast.messages("/fusion/diagnostics"):
        d = fast.decode(r)
        t_pose_ns = d["t_capture_ns"] + d["latency_ms"] * 1e6  # fusion's t_publish_ns
        lat_ms.append((r.t_rx_ns - t_pose_ns) / 1e6)
    assert len(lat_ms) >= 2 * PHASE_S * FPS
    # The bar (p99 <= 50 ms) is measured by bench/bench_live.py on a quiet machine; here the
    # suite (and whatever else runs) shares two cores: measured p50 10-30 ms, p99 40-200 ms
    # under a load of 10. A queue that backs up adds seconds.
    assert np.percentile(lat_ms, 50) <= 50.0 and np.percentile(lat_ms, 99) <= 300.0, \
        np.percentile(lat_ms, [50, 99])


def test_a_slow_viewer_does_not_slow_the_pose_stream(session):
    poses = session["poses"]
    (a0, a1), (b0, b1), (c0, c1) = session["windows"]

    def rate(t0, t1):
        return np.count_nonzero((poses >= t0) & (poses < t1)) / ((t1 - t0) / 1e9)

    # Poses by capture time (a burst of late poses after a stall of the machine does not count
    # twice); without the slow viewer before and after (the machine's load drifts), and with it
    rate_alone, rate_slow = (rate(a0, a1) + rate(c0, c1)) / 2, rate(b0, b1)
    assert rate_alone >= 0.7 * FPS, rate_alone
    # within 10 %, plus one pose of counting granularity per window
    assert abs(rate_slow - rate_alone) <= 0.1 * rate_alone + 1 / PHASE_S, (rate_alone, rate_slow)
    # the slow viewer really was slow: it got far fewer messages than the fast one did meanwhile
    fast, slow = session["fast"], session["slow"]
    fast_meanwhile = sum(1 for r in fast.received if b0 <= r.t_rx_ns < b1)
    slow_meanwhile = sum(1 for r in slow.received if b0 <= r.t_rx_ns < b1)
    assert slow_meanwhile <= 1.2 * PHASE_S / SLOW_DELAY_S < 0.5 * fast_meanwhile, \
        (slow_meanwhile, fast_meanwhile)
    # and the live server never dropped a sample on its own conversion queue
    stats = [fast.decode(r) for r in fast.messages("/live/stats")]
    assert stats and stats[-1]["dropped"] == 0 and stats[-1]["viewers"] >= 1, stats[-1:]


def test_replay_into_a_default_fusion_finds_it_and_the_new_recording_has_one_timeline(session, tmp_path):
    src = session["path"]
    images = [m.log_time for _s, ch, m in read_messages(src) if ch.topic.endswith("/image")]
    span0, span1 = min(images), max(images)
    out = tmp_path / "replayed.mcap"
    port = find_free_tcp_port()
    poses: list[int] = []
    lock = threading.Lock()

    def on_pose(sample):
        with lock:
            poses.append(decode(sample.payload.to_bytes()).t_capture_ns)

    fusion_up = threading.Event()
    with open_session(loopback_config(listen_port=port)) as zs:
        zs.declare_subscriber("handtrack/default/fusion/pose", on_pose)
        zs.declare_subscriber("handtrack/default/fusion/status", lambda _s: fusion_up.set())
        procs = [_spawn("services.fusion.service", port, "--mode", "type2", rig=None),
                 _spawn("services.recorder", port, "--out", str(out), rig=None)]
        # replay once fusion listens (its first status follows its subscriptions; its start-up,
        # loading the compiled loops and the prior, takes 1-5 s with the machine's load)
        assert fusion_up.wait(30.0), "fusion-service published no status in 30 s"
        time.sleep(0.5)
        replay = subprocess.run([sys.executable, "-m", "services.recorder", "replay", str(src), "--rate", "4",
                                 "--no-progress", "--connect", f"tcp/127.0.0.1:{port}",
                                 "--no-multicast-scouting"],
                                cwd=ROOT, capture_output=True, text=True, timeout=60)
        time.sleep(0.5)
        stop_processes(procs)
    assert replay.returncode == 0, replay.stderr[-2000:]
    # one line says where the replay went and why
    notice = [line for line in replay.stderr.splitlines()
              if "rig 'demo'" in line and "--rig-name demo" in line]
    assert len(notice) == 1 and "handtrack/default/" in notice[0], replay.stderr[-2000:]
    recorded = {decode(m.data).t_capture_ns for _s, ch, m in read_all_messages(src)
                if ch.message_encoding == MSGPACK and ch.topic.endswith("/fusion/pose")}
    # at 4x a loaded fusion skips some sets (measured: 77 % re-computed); without the rig
    # fallback it gets none
    assert len(set(poses) & recorded) >= 0.5 * len(recorded), (len(poses), len(recorded))
    # one timeline: every channel starts and ends within the original session's span (the
    # last records, written while the recorder stops, may lie up to 2.5 s after the last image)
    first, last = {}, {}
    for _s, ch, m in read_messages(out):
        first.setdefault(ch.topic, m.log_time)
        last[ch.topic] = m.log_time
    assert {"/cam0/calibration", "/tf", "/fusion/status", "/recorder/stats",
            "handtrack/default/cam/cam0/info"} <= set(first)
    for topic in first:
        assert span0 <= first[topic] <= span0 + 2.0e9, (topic, (first[topic] - span0) / 1e9)
        assert span0 <= last[topic] <= span1 + 2.5e9, (topic, (last[topic] - span1) / 1e9)
    # the camera calibration and the camera frames on /tf are valid at each camera's first image
    msgs = decode_protobuf(read_messages(out))
    for cam in ("cam0", "cam1"):
        t_image = msgs[f"/{cam}/image"][0][0]
        assert msgs[f"/{cam}/calibration"][0][0] <= t_image
        tf_cam = [t for t, m in msgs["/tf"] if any(tr.child_frame_id == cam for tr in m.transforms)]
        assert tf_cam and tf_cam[0] <= t_image


def test_handtrack_live_cli_usage_errors_and_the_non_loopback_warning():
    from services.live.server import main

    assert main(["--port", "70000"]) == 2
    assert main(["--backlog", "0"]) == 2
    with pytest.raises(SystemExit) as exc:
        main(["--rig-name", "bad/rig"])
    assert exc.value.code == 2
    proc = subprocess.Popen([sys.executable, "-m", "services.live", "--host", "0.0.0.0", "--port", "0",
                             "--no-multicast-scouting", "--listen", f"tcp/127.0.0.1:{find_free_tcp_port()}"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines = []
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and not any("serving" in s for s in lines):
        lines.append(proc.stderr.readline())
    stop_processes([proc])
    text = "".join(lines)
    assert "binding 0.0.0.0" in text and "without authentication" in text, text
    assert proc.returncode == 0


def test_the_capture_clock_uses_the_least_delayed_recent_message():
    from services.recorder.view import CaptureClock

    clock = CaptureClock(window_ns=2_000_000_000)
    assert clock.map(5_000_000_000) is None  # nothing timed seen yet
    clock.observe(t_capture_ns=1_000_000_000, t_recv_ns=101_005_000_000)  # replayed 100 s later, 5 ms late
    clock.observe(t_capture_ns=1_000_000_000, t_recv_ns=101_300_000_000)  # a frame 300 ms late
    assert clock.map(101_300_000_000) == 1_295_000_000  # the late one keeps its lateness
    assert clock.map(0) == 1_000_000_000  # never before the first capture
    clock.observe(t_capture_ns=4_000_000_000, t_recv_ns=104_050_000_000)  # 3 s later: only 50 ms late
    assert clock.offset_ns == 4_000_000_000 - 104_050_000_000  # the 5 ms offset left the 2 s window
