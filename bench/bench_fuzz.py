"""Fusion under a fuzz load (issue 14, item 5): pose rate and latency while a hostile peer
floods the features key with malformed samples and valid features of 20 cameras fusion has
no calibration for, and the cost of rejecting each kind of bad sample against decoding a
good one. In-process type2 fusion fed by the synthetic two-camera rig at 20 fps over Zenoh
on loopback; quiet and loaded windows of MEASURE_S each, measured in the same run."""

from __future__ import annotations

import threading
import time
import timeit

import msgpack
import numpy as np
import zenoh

from common import keys
from common import messages as M
from common.hand_model import load_hand_model
from common.obs_model import ObservationModel, load_default_prior
from common.sync import FrameSetSync
from common.transport import declare_alive_token, declare_publisher, find_free_tcp_port, loopback_config
from services.fusion.service import FusionService
from services.fusion.tracker import Mode, Tracker, TrackerConfig
from services.recorder.synthetic import SyntheticRig

RIG = "benchfuzz"
FPS = 20.0
WARMUP_S = 3.0
MEASURE_S = 8.0
LOAD_PER_S = 1500.0  # offered; the outside check sent about 3,000 payloads in bursts


def _reject_costs(rig: SyntheticRig) -> dict[str, float]:
    now = time.time_ns()
    wire = rig.features(rig.cams[0], rig.pose_at(1.0), 1, now - 3_000_000).to_wire()
    cases = {
        "good": msgpack.packb(wire),
        "bad_time": msgpack.packb({**wire, "t_capture_ns": M.INT63_MAX, "t_publish_ns": M.INT63_MAX}),
        "key_mismatch": msgpack.packb({**wire, "cam_id": "cam1"}),
        "not_msgpack": msgpack.packb(wire)[:-2],
        "bad_field_last": msgpack.packb({**wire, "timings_ms": {"x": -1.0}}),  # fails on the last field
    }
    out = {}
    for name, payload in cases.items():
        def once(p=payload) -> None:
            try:
                M.decode(p, "features", key_cam_id="cam0", now_ns=time.time_ns())
            except M.MessageError:
                pass
        out[f"fuzz_decode_{name}_us"] = round(min(timeit.repeat(once, number=50, repeat=7)) / 50 * 1e6, 1)
    return out


def bench_fuzz() -> dict:
    hand = load_hand_model()
    model = ObservationModel(hand, prior=load_default_prior())
    tracker = Tracker(hand, model, TrackerConfig(mode=Mode.TYPE2))
    service = FusionService(tracker, Mode.TYPE2, RIG, FrameSetSync(5_000_000, 40_000_000))
    rig = SyntheticRig(n_cams=2, jpeg_variants=1)
    figures = _reject_costs(rig)
    port = find_free_tcp_port()
    sessions = [zenoh.open(loopback_config(listen_port=port))]
    sessions += [zenoh.open(loopback_config(connect_ports=[port])) for _ in range(3)]
    fusion_s, cam_s, bad_s, obs_s = sessions
    lock = threading.Lock()
    poses: list[tuple[float, float]] = []  # (arrival, latency ms)

    def on_pose(sample) -> None:
        m = M.decode(sample.payload.to_bytes())
        with lock:
            poses.append((time.monotonic(), (m.t_publish_ns - m.t_capture_ns) / 1e6))

    stop = threading.Event()

    def cameras() -> None:
        tokens = [declare_alive_token(cam_s, keys.alive_cam(RIG, c.cam_id)) for c in rig.cams]
        pubs = {c.cam_id: (declare_publisher(cam_s, keys.cam_features(RIG, c.cam_id)),
                           declare_publisher(cam_s, keys.cam_info(RIG, c.cam_id))) for c in rig.cams}
        t0, seq, info_due = time.monotonic(), 0, 0.0
        while not stop.is_set():
            now = time.monotonic()
            t_ns = time.time_ns() - 3_000_000  # synthetic t_publish = t_capture + 3 ms
            pose = rig.pose_at(now - t0)
            for c in rig.cams:
                feats, info = pubs[c.cam_id]
                if now >= info_due:
                    info.put(rig.info(c, time.time_ns()))
                feats.put(rig.features(c, pose, seq, t_ns))
            info_due = now + 1.0 if now >= info_due else info_due
            seq += 1
            stop.wait(max(0.0, t0 + seq / FPS - time.monotonic()))
        for t in tokens:
            t.undeclare()

    fusion = threading.Thread(target=service.run, args=(fusion_s,), daemon=True)
    cams = threading.Thread(target=cameras, daemon=True)
    try:
        fusion.start()
        obs_s.declare_subscriber(keys.fusion_pose(RIG), on_pose)
        time.sleep(0.5)
        cams.start()
        time.sleep(WARMUP_S + MEASURE_S)
        t_load = time.monotonic()
        sent = 0
        while time.monotonic() - t_load < MEASURE_S:
            now = time.time_ns()
            w = rig.features(rig.cams[0], rig.pose_at(1.0), 1, now - 3_000_000).to_wire()
            batch = [("cam0", b"\xc1"), ("cam0", msgpack.packb({**w, "v": 2})),
                     ("cam0", msgpack.packb({**w, "cam_id": "cam1"})),
                     ("cam0", msgpack.packb({**w, "t_capture_ns": M.INT63_MAX, "t_publish_ns": M.INT63_MAX})),
                     ("cam0", msgpack.packb({**w, "timings_ms": {"x": -1.0}}))]
            batch += [(f"fz{i}", msgpack.packb({**w, "cam_id": f"fz{i}"})) for i in range(20)]
            for cam_id, payload in batch:
                bad_s.put(keys.cam_features(RIG, cam_id), payload)
            sent += len(batch)
            time.sleep(len(batch) / LOAD_PER_S)
        t_end = time.monotonic()
    finally:
        stop.set()
        service.stop_event.set()
        cams.join(5)
        fusion.join(5)
        for s in reversed(sessions):
            s.close()

    def window(a: float, b: float) -> tuple[float, float, float]:
        with lock:
            lat = [ms for t, ms in poses if a <= t <= b]
        return len(lat) / (b - a), float(np.percentile(lat, 50)), float(np.percentile(lat, 99))

    quiet, loaded = window(t_load - MEASURE_S, t_load), window(t_load, t_end)
    figures.update({
        "fuzz_load_samples_per_s": round(sent / (t_end - t_load)),
        "fuzz_pose_hz_quiet": round(quiet[0], 1), "fuzz_pose_hz_loaded": round(loaded[0], 1),
        "fuzz_latency_ms_p50_quiet": round(quiet[1], 1), "fuzz_latency_ms_p50_loaded": round(loaded[1], 1),
        "fuzz_latency_ms_p99_quiet": round(quiet[2], 1), "fuzz_latency_ms_p99_loaded": round(loaded[2], 1),
    })
    return figures
