"""handtrack-live: CPU per viewer, pose-to-viewer latency, and the SDK's schemas vs view.py's.

A session on loopback Zenoh (two sim cameras at 30 fps replaying pre-rendered frames, type2
fusion, `handtrack-live` as its own process) is watched by 0, 1, 3, 3, 1, then 0 Foxglove
WebSocket clients in this process, each subscribed to every channel. The live process's CPU
time (/proc/<pid>/stat, user + system) over each window gives its share of one core (mean of
the two windows of each count); the increment over 0 viewers, per viewer, is the cost of a
viewer. Latency: a viewer's receive
time of /fusion/diagnostics minus fusion's t_publish_ns of that pose.

The SDK comparison (item 2 of issue 16): building and encoding one skeleton SceneUpdate
(26 spheres, 24 bones, a label) with view.py (python protobuf, foxglove-schemas-protobuf)
and with foxglove-sdk's own message classes, and whether the two schemas are the same bytes.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from common.transport import find_free_tcp_port, loopback_config, open_session
from services.lifecycle import stop_processes

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from foxglove_ws import FoxgloveClient  # noqa: E402

RIG = "benchlive"
WARMUP_S = 6.0
MEASURE_S = 6.0
ORDER = (0, 1, 3, 3, 1, 0)  # viewers in each window
SETTLE_S = 1.0  # after (dis)connecting viewers, before a window


def _spawn(module: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", module, *args, "--no-multicast-scouting",
                             "--rig-name", RIG, "--log-level", "WARNING"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def _connect(url: str, timeout_s: float = 15.0) -> FoxgloveClient:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            c = FoxgloveClient(url, keep_data=True)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    c.wait_topics(["/cam0/image", "/cam1/image", "/hand/skeleton", "/fusion/diagnostics"])
    c.subscribe(sorted(c.channels))
    return c


def _window(pid: int) -> float:
    """The live process's share of one core (%) over MEASURE_S."""
    c0, t0 = _cpu_s(pid), time.monotonic()
    time.sleep(MEASURE_S)
    return 100.0 * (_cpu_s(pid) - c0) / (time.monotonic() - t0)


def _latencies_ms(client: FoxgloveClient, t0_ns: int, t1_ns: int) -> list[float]:
    out = []
    for r in client.messages("/fusion/diagnostics"):
        if t0_ns <= r.t_rx_ns < t1_ns:
            d = client.decode(r)
            out.append((r.t_rx_ns - d["t_capture_ns"] - d["latency_ms"] * 1e6) / 1e6)
    return out


def _sdk_comparison() -> dict:
    import foxglove.messages as fm
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from mcap_protobuf.schema import build_file_descriptor_set

    from common.hand_model import load_hand_model
    from services.recorder.synthetic import SyntheticRig
    from services.recorder.view import FoxgloveView, _bone_segments, hand_state

    rig = SyntheticRig(2)
    view = FoxgloveView(load_hand_model())
    state = hand_state(rig.fused(rig.pose_at(0.3), 0, 1_000_000_000), view.hand)
    n = 300

    t = time.perf_counter()
    for _ in range(n):
        view._skeleton(state, "fused", (0.1, 0.85, 1.0, 1.0), "fused").SerializeToString()
    protobuf_us = (time.perf_counter() - t) / n * 1e6

    joints = state.skeleton_points()
    segs = _bone_segments(joints).reshape(-1, 3)
    ring_pts = state.points_m[:, 3, :]

    def sdk_skeleton() -> bytes:
        color = fm.Color(r=0.1, g=0.85, b=1.0, a=1.0)
        ident = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        size = fm.Vector3(x=0.01, y=0.01, z=0.01)
        spheres = [fm.SpherePrimitive(pose=fm.Pose(position=fm.Vector3(x=float(p[0]), y=float(p[1]),
                                                                       z=float(p[2])), orientation=ident),
                                      size=size, color=color)
                   for p in np.concatenate([joints, ring_pts])]
        line = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.004, color=color,
                                pose=fm.Pose(orientation=ident),
                                points=[fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in segs])
        text = fm.TextPrimitive(pose=fm.Pose(orientation=ident), billboard=True, font_size=14.0,
                                scale_invariant=True, color=color, text="fused")
        entity = fm.SceneEntity(frame_id="world", id="fused", lines=[line], spheres=spheres, texts=[text],
                                metadata=[fm.KeyValuePair(key="status", value="tracking")])
        return fm.SceneUpdate(entities=[entity]).encode()

    t = time.perf_counter()
    for _ in range(n):
        sdk_skeleton()
    sdk_us = (time.perf_counter() - t) / n * 1e6
    # MCAP writing: the recorder's McapSink vs the SDK's writer, same JPEG-sized messages, zstd
    import tempfile

    import foxglove

    from services.recorder.mcapio import McapSink

    payload = rig.frame(rig.cams[0], 0, 1_000_000_000).data
    n_write = 1500
    with tempfile.TemporaryDirectory() as tmp:
        sink = McapSink(Path(tmp) / "a.mcap", fsync=False)
        cid = sink.raw_channel("handtrack/x/cam/cam0/frame", "frame")
        t = time.perf_counter()
        for i in range(n_write):
            sink.write(cid, payload, 1_000_000_000 + i * 1000)
        sink.close()
        sink_us = (time.perf_counter() - t) / n_write * 1e6
        ctx = foxglove.Context()
        writer = foxglove.open_mcap(str(Path(tmp) / "b.mcap"), context=ctx)
        ch = foxglove.Channel("handtrack/x/cam/cam0/frame", message_encoding="msgpack", context=ctx,
                              schema=foxglove.Schema(name="handtrack.frame", encoding="", data=b""))
        t = time.perf_counter()
        for i in range(n_write):
            ch.log(payload, log_time=1_000_000_000 + i * 1000)
        writer.close()
        sdk_write_us = (time.perf_counter() - t) / n_write * 1e6
    ours = build_file_descriptor_set(SceneUpdate).SerializeToString()
    sdk_schema = fm.SceneUpdate.get_schema()
    return {"skeleton_encode_us_view_protobuf": round(protobuf_us, 1),
            "skeleton_encode_us_sdk_messages": round(sdk_us, 1),
            "mcap_write_us_per_msg_recorder_sink": round(sink_us, 1),
            "mcap_write_us_per_msg_sdk_writer": round(sdk_write_us, 1),
            "sdk_scene_update_schema_same_bytes": float(sdk_schema.data == ours),
            "sdk_scene_update_schema_name_same": float(sdk_schema.name == "foxglove.SceneUpdate"
                                                       and sdk_schema.encoding == "protobuf")}


def bench_live() -> dict:
    port, ws_port = find_free_tcp_port(), find_free_tcp_port()
    procs = [_spawn("services.fusion.service", "--mode", "type2", "--listen", f"tcp/127.0.0.1:{port}")]
    live = _spawn("services.live", "--port", str(ws_port), "--connect", f"tcp/127.0.0.1:{port}")
    procs.append(live)
    time.sleep(1.0)
    for cam in ("cam0", "cam1"):
        procs.append(_spawn("services.camera_agent.agent", "--id", cam, "--source", "sim", "--fps", "30",
                            "--prerender-frames", "90", "--connect", f"tcp/127.0.0.1:{port}"))
    url = f"ws://127.0.0.1:{ws_port}"
    figures: dict[str, float] = {}
    clients: list[FoxgloveClient] = []
    try:
        with open_session(loopback_config(connect_ports=[port])):
            time.sleep(WARMUP_S)
            cpu: dict[int, list[float]] = {0: [], 1: [], 3: []}
            lat: list[float] = []
            rate, nan = 0.0, float("nan")
            for n in ORDER:  # a palindrome: a linear drift of the machine's load cancels out
                while len(clients) < n:
                    clients.append(_connect(url))
                while len(clients) > n:
                    clients.pop().close()
                time.sleep(SETTLE_S)
                t0 = time.time_ns()
                cpu[n].append(_window(live.pid))
                t1 = time.time_ns()
                if n == 1 and not lat:
                    lat = _latencies_ms(clients[0], t0, t1)
                    rate = sum(1 for r in clients[0].received if t0 <= r.t_rx_ns < t1) / ((t1 - t0) / 1e9)
            cpu = {n: float(np.mean(v)) for n, v in cpu.items()}
            figures = {
                "live_cpu_pct_0_viewers": round(cpu[0], 2),
                "live_cpu_pct_1_viewer": round(cpu[1], 2),
                "live_cpu_pct_3_viewers": round(cpu[3], 2),
                "live_cpu_pct_first_viewer": round(cpu[1] - cpu[0], 2),  # includes the serialization
                "live_cpu_pct_per_viewer_of_3": round((cpu[3] - cpu[0]) / 3, 2),
                "live_pose_to_viewer_ms_p50": round(float(np.percentile(lat, 50)), 2) if lat else nan,
                "live_pose_to_viewer_ms_p99": round(float(np.percentile(lat, 99)), 2) if lat else nan,
                "live_viewer_msgs_per_s": round(rate, 1),
            }
    finally:
        for c in clients:
            c.close()
        stop_processes(procs)
    figures.update(_sdk_comparison())
    return figures


if __name__ == "__main__":
    for k, v in bench_live().items():
        print(f"{k:40s} {v}")
