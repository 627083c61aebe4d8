"""Free-running cameras live, as real processes over real Zenoh on loopback: sim agents out of
phase paired by fusion-service; two agents replaying copies of one video with one --start-at,
started 2 s apart; a file source whose consumer is slower than the frame period."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest

from common.hand_model import load_hand_model
from common.messages import decode
from common.rig import default_sim_rig_path, load_rig
from common.sync import FrameSetSync
from common.transport import find_free_tcp_port, loopback_config, open_session
from services.camera_agent.sources import VideoFileSource, parse_start_at
from services.lifecycle import stop_processes
from sim.source import FreeRunClock

RIG = "frtest"


def _spawn(module: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", module, *args, "--no-multicast-scouting",
                             "--rig-name", RIG, "--log-level", "WARNING"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


class Collector:
    def __init__(self):
        self.lock = threading.Lock()
        self.by_key: dict[str, list] = {}

    def __call__(self, sample):
        msg = decode(sample.payload.to_bytes())
        key = str(sample.key_expr).split(f"{RIG}/", 1)[1]
        with self.lock:
            self.by_key.setdefault(key, []).append((time.monotonic(), msg))

    def get(self, key: str, since: float = 0.0) -> list:
        with self.lock:
            return [m for t, m in self.by_key.get(key, []) if t >= since]


def test_sim_agents_out_of_phase_are_paired_by_fusion():
    port = find_free_tcp_port()
    fusion = _spawn("services.fusion.service", "--mode", "type2", "--listen", f"tcp/127.0.0.1:{port}")
    time.sleep(1.0)
    connect = ("--connect", f"tcp/127.0.0.1:{port}")
    # 23 ms apart at 30 fps: with the old 5 ms tolerance no set would pair.
    cams = [_spawn("services.camera_agent.agent", "--id", "cam0", "--source", "sim", "--ideal", *connect),
            _spawn("services.camera_agent.agent", "--id", "cam1", "--source", "sim", "--ideal",
                   "--phase-ms", "23", "--rate-ppm", "-300", "--jitter-ms", "0.5", *connect)]
    collector = Collector()
    try:
        with open_session(loopback_config(connect_ports=[port])) as session:
            session.declare_subscriber(f"handtrack/{RIG}/**", collector)
            time.sleep(4.0)
            t_warm = time.monotonic()
            time.sleep(5.0)
            poses = collector.get("fusion/pose", since=t_warm)
            status = collector.get("fusion/status")
    finally:
        stop_processes([fusion, *cams])
    assert fusion.returncode == 0, fusion.stderr.read()[-2000:]
    assert len(poses) >= 100, len(poses)
    both = np.mean([set(m.cameras_used) == {"cam0", "cam1"} for m in poses])
    assert both >= 0.95, both
    detail = status[-1].detail
    # The phase cam1 - cam0 of the nearest frames when the status was sent (it drifts 0.3 ms/s).
    clocks = [FreeRunClock(30.0), FreeRunClock(30.0, phase_ms=23, rate_ppm=-300)]
    t_ref = clocks[0].slot_time_ns(clocks[0].slot(status[-1].t_publish_ns) - 15)  # ~the last 2 s
    near = [clocks[1].slot_time_ns(clocks[1].slot(t_ref) + d) - t_ref for d in (0, 1)]
    expected_ms = min(near, key=abs) / 1e6
    assert abs(detail["phase_ms.cam1"] - expected_ms) < 2.0, (detail, expected_ms)
    assert abs(detail["rate_fps.cam0"] - 30.0) < 0.01, detail
    assert abs(detail["rate_fps.cam1"] - 30.0 * (1 - 300e-6)) < 0.02, detail
    assert abs(detail["tolerance_ms"] - 1e3 / 60) < 0.5, detail
    assert detail["reference_cam"] == "cam0"


def _write_video(path, n_frames: int, fps: float = 30.0) -> None:
    """A short video of rendered glove frames (a few distinct renders, cycled)."""
    from sim.source import SimSource

    rig = load_rig(default_sim_rig_path())
    cam = rig.cameras["cam0"]
    source = SimSource(cam, load_hand_model(None), seed=3)
    renders = [source.capture(1_800_000_000_000_000_000 + k * 66_666_666).image_bgr for k in range(12)]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (cam.width_px, cam.height_px))
    for k in range(n_frames):
        writer.write(renders[k % len(renders)])
    writer.release()


def test_start_at_replays_two_copies_in_step(tmp_path):
    files = [tmp_path / "cam0.avi", tmp_path / "cam1.avi"]
    _write_video(files[0], 150)
    files[1].write_bytes(files[0].read_bytes())
    port = find_free_tcp_port()
    start = parse_start_at("now+5.5s")
    collector = Collector()
    procs = []
    with open_session(loopback_config(listen_port=port)) as session:
        session.declare_subscriber(f"handtrack/{RIG}/cam/*/features", collector)
        try:
            for k, (cam_id, f) in enumerate(zip(("cam0", "cam1"), files, strict=True)):
                if k:
                    time.sleep(2.0)  # the second agent starts 2 s after the first
                procs.append(_spawn("services.camera_agent.agent", "--id", cam_id, "--source", str(f),
                                    "--rig", str(default_sim_rig_path()), "--start-at", f"{start / 1e9:.6f}",
                                    "--no-frames", "--connect", f"tcp/127.0.0.1:{port}"))
            for p in procs:
                p.wait(timeout=25)
        finally:
            stop_processes(procs)
    for p in procs:
        assert p.returncode == 0, p.stderr.read()[-2000:]
    feats = {c: [m for _, m in collector.by_key.get(f"cam/{c}/features", [])] for c in ("cam0", "cam1")}
    assert min(len(v) for v in feats.values()) >= 140, {c: len(v) for c, v in feats.items()}
    # Stamps on the shared start instant: frame k of either file at start + k / 30 s.
    for msgs in feats.values():
        offsets = np.array([m.t_capture_ns - start for m in msgs])
        assert np.all(np.abs(offsets - np.array([m.seq for m in msgs]) * 1e9 / 30) < 1e5)
    # Paired as fusion pairs them: frame k with frame k.
    sync = FrameSetSync(tolerance_ns=int(1e9 / 60), deadline_ns=40_000_000, reference_cam="cam0")
    sync.set_cameras(["cam0", "cam1"])
    events = sorted((m.t_capture_ns, m.cam_id, m) for v in feats.values() for m in v)
    sets = []
    for t, c, m in events:
        sync.add(c, t, m, now_ns=t)
        sets += sync.poll(now_ns=t)
    sets += sync.poll(now_ns=events[-1][0] + 10**12)
    correct = sum(len(s.items) == 2 and s.items["cam0"].seq == s.items["cam1"].seq for s in sets)
    wrong = sum(len(s.items) == 2 and s.items["cam0"].seq != s.items["cam1"].seq for s in sets)
    assert wrong == 0 and correct >= 0.99 * len(sets), (correct, wrong, len(sets))


def test_a_slow_consumer_of_a_file_stays_current_and_counts_skips(tmp_path):
    path = tmp_path / "clip.avi"
    _write_video(path, 90)
    source = VideoFileSource(str(path))
    lags_ms, skipped, seen = [], 0, 0
    for cap in source.frames():
        lags_ms.append((time.time_ns() - cap.t_capture_ns) / 1e6)
        skipped += cap.skipped_before
        seen += 1
        time.sleep(0.05)  # a consumer slower than the 33 ms frame period
    # Every frame was either delivered or counted (the last few skipped ones follow no frame).
    assert skipped <= source.skipped <= skipped + 2 and source.skipped + seen == 90, (skipped, seen)
    # 50 ms a frame at 30 fps: a frame more than one period late is skipped, about one in three.
    assert 20 <= source.skipped <= 46, source.skipped
    assert max(lags_ms) < 40.0, max(lags_ms)  # never behind by more than a frame (+ scheduling)


def test_start_at_parsing():
    assert parse_start_at("now+5s", now_ns=10) == 10 + 5_000_000_000
    assert parse_start_at("now + 250ms", now_ns=0) == 250_000_000
    assert parse_start_at("1765900000.25") == 1_765_900_000_250_000_000
    assert parse_start_at("2026-12-17T03:00:00Z") == parse_start_at("2026-12-17T03:00:00+00:00")
    for bad in ("soon", "now-5s", "-3", ""):
        with pytest.raises(ValueError):
            parse_start_at(bad)


def test_fusion_warns_of_a_constant_seq_offset_between_files(caplog):
    """Two video files started 26 frames apart (issue 13): frame k of cam0 always pairs with
    frame k+26 of cam1. The fusion service reports the offset and logs a warning."""
    from common.messages import CameraInfoMsg
    from common.obs_model import ObservationModel
    from common.observation import ideal_observation
    from services.camera_agent.agent import observation_to_msg
    from services.fusion.service import FusionService
    from services.fusion.tracker import Mode, Tracker, TrackerConfig
    from sim.motion import GloveMotion

    hand, rig = load_hand_model(None), load_rig(default_sim_rig_path())
    tracker = Tracker(hand, ObservationModel(hand), TrackerConfig(mode=Mode.TYPE2))
    sync = FrameSetSync(tolerance_ns=5_000_000, deadline_ns=40_000_000)
    service = FusionService(tracker, Mode.TYPE2, RIG, sync, auto_tolerance=True)
    for cam in rig.cameras.values():
        service.on_info("", CameraInfoMsg.from_camera_model(cam, time.time_ns(), source="video"))
    motion = GloveMotion(hand, seed=4)
    rng = np.random.default_rng(0)
    t0 = 1_800_000_000_000_000_000
    period_ns = int(1e9 / 30)
    poses = 0
    with caplog.at_level("WARNING", logger="fusion-service"):
        for k in range(80):
            t = t0 + k * period_ns
            for cam_id, seq in (("cam0", k), ("cam1", k + 26)):
                cam = rig.cameras[cam_id]
                obs = ideal_observation(motion.pose(t), cam, hand, t, 0.3, rng)
                service.on_features("", observation_to_msg(obs, seq, cam.width_px, cam.height_px, {}))
            for fs in sync.poll(time.monotonic_ns()):
                poses += service.process(fs) is not None
    assert poses >= 75
    detail = service.status_msg().detail
    assert detail["seq_offset.cam1"] == 26 and detail["reference_cam"] == "cam0"
    assert abs(detail["tolerance_ms"] - 1e3 / 60) < 0.1  # half the measured period, not 5 ms
    messages = [r.getMessage() for r in caplog.records]
    assert any("26 frames apart" in m for m in messages), messages
