"""Fuzz over real Zenoh: a hostile peer against a running fusion service and recorder.

A real FusionService (type2, in-process) and Recorder on loopback Zenoh, fed by a synthetic
two-camera rig (valid features, camera info and liveliness tokens) so poses flow. A hostile
peer then sends, on every key they subscribe to, malformed payloads of every message type
and the hostile-but-valid cases of issue 14: far-future stamps, bad key chunks, 4-key array
maps, non-string map keys, nil arrays, and more camera ids (info and tokens) than the
64-camera table holds. Asserted: poses keep flowing (no gap over 1 s), every bad sample is
counted under its reason of docs/protocol.md with the exact count, the camera table stays
within its cap and every status message is valid.

`make test` runs one round (a few seconds). HANDTRACK_FUZZ_S=60 repeats the malformed
rounds for 60 s (the cap phases run once).
"""

from __future__ import annotations

import os
import threading
import time
from collections import Counter

import msgpack
import numpy as np
import pytest
import zenoh

from common import keys
from common import messages as M
from common.hand_model import load_hand_model
from common.obs_model import ObservationModel, load_default_prior
from common.sync import FrameSetSync
from common.transport import declare_alive_token, declare_publisher, find_free_tcp_port, loopback_config
from services.fusion.service import FusionService
from services.fusion.tracker import Mode, Tracker, TrackerConfig
from services.recorder.recorder import Recorder, RecorderConfig
from services.recorder.synthetic import SyntheticRig

RIG = "fuzz"
FUZZ_S = float(os.environ.get("HANDTRACK_FUZZ_S", "0"))
FPS = 20.0
HOUR_NS = 3600 * 10**9
BLOCK = zenoh.CongestionControl.BLOCK


def _k(tail: str) -> str:
    return f"handtrack/{RIG}/{tail}"


class Cameras(threading.Thread):
    """The synthetic rig's two cameras: tokens, info every second, features at FPS."""

    def __init__(self, session: zenoh.Session, rig: SyntheticRig):
        super().__init__(daemon=True)
        self.session, self.rig, self.stop = session, rig, threading.Event()
        self.tokens = [declare_alive_token(session, keys.alive_cam(RIG, c.cam_id)) for c in rig.cams]
        self.pubs = {c.cam_id: (declare_publisher(session, keys.cam_features(RIG, c.cam_id)),
                                declare_publisher(session, keys.cam_info(RIG, c.cam_id))) for c in rig.cams}

    def run(self) -> None:
        t0, seq, info_due = time.monotonic(), 0, 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            t_ns = time.time_ns() - 3_000_000  # the synthetic t_publish is t_capture + 3 ms
            pose = self.rig.pose_at(now - t0)
            for cam in self.rig.cams:
                feats, info = self.pubs[cam.cam_id]
                if now >= info_due:
                    info.put(self.rig.info(cam, time.time_ns()))
                feats.put(self.rig.features(cam, pose, seq, t_ns))
            if now >= info_due:
                info_due = now + 1.0
            seq += 1
            self.stop.wait(max(0.0, t0 + seq / FPS - time.monotonic()))


class Observer:
    """Fusion's poses and statuses (the hostile peer's own payloads on these keys are invalid,
    or carry service "fuzz" / seq 1: skipped)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.poses: list[tuple[float, M.PoseMsg]] = []
        self.statuses: list[M.StatusMsg] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        try:
            msg = M.decode(sample.payload.to_bytes())
        except M.MessageError:
            return
        with self.lock:
            if isinstance(msg, M.PoseMsg):
                self.poses.append((time.monotonic(), msg))
            elif isinstance(msg, M.StatusMsg) and msg.service == "fusion":
                self.statuses.append(msg)


# --- the hostile payloads ---------------------------------------------------------------------------


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _valid_wires(rig: SyntheticRig) -> dict[str, dict]:
    """One fresh valid wire map per message type, for cam0 (stamps: now)."""
    now = time.time_ns()
    cam = rig.cams[0]
    pose = rig.pose_at(1.0)
    feats = rig.features(cam, pose, 1, now - 3_000_000)
    assert feats.markers and feats.fingertips
    return {
        "features": feats.to_wire(),
        "camera_info": rig.info(cam, now).to_wire(),
        "frame": M.FrameMsg("cam0", 1, now, now, 64, 48, "jpeg", b"\xff\xd8\xff" + bytes(64)).to_wire(),
        "reference_pose": M.ReferencePoseMsg(now, now, "world", pose, "fuzz").to_wire(),
        "pose": M.PoseMsg.from_pose_vector(pose, t_capture_ns=now, t_publish_ns=now, mode="type2",
                                           frame_id="world", seq=1, status="tracking").to_wire(),
        "status": M.StatusMsg(now, "fuzz", {"poses": 1}, {"cam0": "up"}, {}).to_wire(),
    }


ARRAY_FIELD = {  # (path to an array map) per type; frame and status carry none
    "features": ("markers", 0, "corners_px"),
    "camera_info": ("K",),
    "reference_pose": ("pose",),
    "pose": ("root_position_m",),
}


def _at(wire: dict, path: tuple):
    obj = wire
    for p in path[:-1]:
        obj = obj[p]
    return obj, path[-1]


def malformed(type_name: str, wire: dict, big: bool) -> list[tuple[str, bytes]]:
    """(spec reason, payload) of every malformed variant of one valid wire map."""
    out: list[tuple[str, bytes]] = []
    good = _pack(wire)
    out += [("not_msgpack", b"\xc1"), ("not_msgpack", good[:-3]), ("not_msgpack", _pack([1, 2])),
            ("not_msgpack", good + b"\x00")]
    out.append(("not_msgpack", _pack({**wire, 7: 1})))  # a non-string map key (int)
    out.append(("not_msgpack", _pack({**wire, b"bin": 1})))  # a non-string map key (bin)
    out.append(("bad_version", _pack({**wire, "v": 2})))
    out.append(("bad_version", _pack({k: v for k, v in wire.items() if k != "v"})))
    out.append(("wrong_type", _pack({**wire, "type": "bogus"})))
    other = "status" if type_name != "status" else "pose"
    out.append(("wrong_type", _pack({**wire, "type": other})))
    field = next(k for k in wire if k not in ("v", "type"))
    out.append(("bad_field", _pack({k: v for k, v in wire.items() if k != field})))
    if type_name in ARRAY_FIELD:
        w = msgpack.unpackb(good, raw=False)
        obj, last = _at(w, ARRAY_FIELD[type_name])
        obj[last] = {**obj[last], "extra": 1}  # a fourth key
        out.append(("bad_array", _pack(w)))
        w = msgpack.unpackb(good, raw=False)
        obj, last = _at(w, ARRAY_FIELD[type_name])
        obj[last] = None  # nil where an array is required
        out.append(("bad_array", _pack(w)))
    now = time.time_ns()
    for name in ("t_capture_ns", "t_publish_ns"):
        if name in wire:
            # far in the future: now + 1 h and 2^63-1 (t_publish follows, to keep it >= t_capture)
            for t in (now + HOUR_NS, M.INT63_MAX):
                out.append(("bad_time", _pack({**wire, name: t, "t_publish_ns": t})))
    if "t_capture_ns" in wire:
        out.append(("bad_time", _pack({**wire, "t_publish_ns": wire["t_capture_ns"] - 1})))
    if "cam_id" in wire:
        out.append(("key_mismatch", _pack({**wire, "cam_id": "cam1"})))
    if big:
        limit = M.MAX_PAYLOAD_BYTES[M.MsgType(type_name)]
        out.append(("too_large", b"\x00" * (limit + 1)))
    return out


KEY_OF_TYPE = {"features": "cam/cam0/features", "camera_info": "cam/cam0/info", "frame": "cam/cam0/frame",
               "reference_pose": "reference/pose", "pose": "fusion/pose", "status": "fusion/status"}
# Camera parts that are not ids (issue 14, item 3); the payload inside is a valid message of "fz0".
BAD_CHUNKS = ["a b", "café", "..", "cam0 ", "x" * 65, "."]


class Hostile:
    """Sends every case on its key and tallies the expected drops per consumer."""

    def __init__(self, session: zenoh.Session):
        self.session = session
        self.fusion: Counter[str] = Counter()  # "<stream>.<reason>"
        self.recorder: Counter[str] = Counter()  # reason
        self.sent = 0

    def put(self, tail: str, payload: bytes, reason: str, fusion_stream: str | None) -> bool:
        try:
            self.session.put(_k(tail), payload, congestion_control=BLOCK)
        except zenoh.ZError:
            return False  # Zenoh itself refuses this key: nobody receives it
        self.sent += 1
        self.recorder[reason] += 1
        if fusion_stream is not None:
            self.fusion[f"{fusion_stream}.{reason}"] += 1
        return True

    def malformed_round(self, rig: SyntheticRig, big: bool) -> None:
        for type_name, wire in _valid_wires(rig).items():
            tail = KEY_OF_TYPE[type_name]
            stream = {"features": "features", "camera_info": "info"}.get(type_name)
            for reason, payload in malformed(type_name, wire, big):
                self.put(tail, payload, reason, stream)
            time.sleep(0.02)

    def bad_key_round(self, rig: SyntheticRig) -> None:
        wires = _valid_wires(rig)
        feats = _pack({**wires["features"], "cam_id": "fz0"})
        info = _pack({**wires["camera_info"], "cam_id": "fz0"})
        for chunk in BAD_CHUNKS:
            self.put(f"cam/{chunk}/features", feats, "unknown_key", "features")
            self.put(f"cam/{chunk}/info", info, "unknown_key", "info")
        self.put("cam/fz0/bogus", feats, "unknown_key", None)  # not a stream: only the recorder sees it


def _fusion_counts(status: M.StatusMsg) -> Counter[str]:
    return Counter({k[len("drop."):]: v for k, v in status.counters.items() if k.startswith("drop.")})


def test_hostile_peer_cannot_stop_poses_and_every_bad_sample_is_counted(tmp_path):
    port, rec_port = find_free_tcp_port(), find_free_tcp_port()
    hand = load_hand_model()
    model = ObservationModel(hand, prior=load_default_prior())
    tracker = Tracker(hand, model, TrackerConfig(mode=Mode.TYPE2))
    service = FusionService(tracker, Mode.TYPE2, RIG, FrameSetSync(5_000_000, 40_000_000))
    rig = SyntheticRig(n_cams=2, jpeg_variants=1)
    observer = Observer()
    recorder = Recorder(RecorderConfig(out=tmp_path / "fuzz.mcap", rig=RIG, raw_only=True, fsync=False))
    sessions = []
    fusion_thread = None
    cams = None
    try:
        fusion_s = zenoh.open(loopback_config(listen_port=port))
        sessions.append(fusion_s)
        rec_s = zenoh.open(loopback_config(listen_port=rec_port, connect_ports=[port]))
        sessions.append(rec_s)
        # Peers do not forward for each other: every peer connects to both services.
        cam_s, bad_s, obs_s = (zenoh.open(loopback_config(connect_ports=[port, rec_port])) for _ in range(3))
        sessions += [cam_s, bad_s, obs_s]
        fusion_thread = threading.Thread(target=service.run, args=(fusion_s,), daemon=True)
        fusion_thread.start()
        recorder.start(rec_s)
        obs_s.declare_subscriber(_k("fusion/*"), observer)
        time.sleep(0.5)
        cams = Cameras(cam_s, rig)
        cams.start()
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            with observer.lock:
                tracking = sum(m.status == "tracking" for _, m in observer.poses)
            if tracking >= 10:
                break
            time.sleep(0.1)
        assert tracking >= 10, "the synthetic rig must be tracked before the fuzz starts"

        hostile = Hostile(bad_s)
        t_start = time.monotonic()
        hostile.malformed_round(rig, big=True)
        hostile.bad_key_round(rig)
        # Far-future stamps of a camera fusion never saw: not a camera, not a stall. Fusion
        # refuses features of an uncalibrated camera before reading them; the recorder reads.
        far = _pack({**_valid_wires(rig)["features"], "cam_id": "fz9",
                     "t_capture_ns": M.INT63_MAX, "t_publish_ns": M.INT63_MAX})
        waiting_before = service.counters["waiting_for_info"]
        hostile.put("cam/fz9/features", far, "bad_time", None)
        # 70 valid camera_info for new ids: the table (64, with cam0 and cam1) takes 62.
        info_wire = _valid_wires(rig)["camera_info"]
        for i in range(70):
            cam_id = f"fy{i:02d}"
            payload = _pack({**info_wire, "cam_id": cam_id})
            bad_s.put(_k(f"cam/{cam_id}/info"), payload, congestion_control=BLOCK)
        hostile.fusion["info.too_many_cameras"] += 8
        hostile.recorder["too_many_cameras"] += 8
        time.sleep(0.3)
        # 70 liveliness tokens for new ids, and a token on a key that is not an id: all refused.
        tokens = [bad_s.liveliness().declare_token(_k(f"alive/cam/fz{i:02d}")) for i in range(70)]
        hostile.fusion["alive.too_many_cameras"] += 70
        try:
            tokens.append(bad_s.liveliness().declare_token(_k("alive/cam/a b")))
            hostile.fusion["alive.unknown_key"] += 1
        except zenoh.ZError:
            pass
        # A valid features sample of yet another camera: the table is full.
        fx = _pack({**_valid_wires(rig)["features"], "cam_id": "fx0"})
        hostile.put("cam/fx0/features", fx, "too_many_cameras", "features")
        while time.monotonic() - t_start < FUZZ_S:
            hostile.malformed_round(rig, big=False)
            hostile.bad_key_round(rig)
            time.sleep(0.2)
        t_end = time.monotonic()

        # Counted exactly: wait for a status that has seen every drop.
        deadline = time.monotonic() + 10
        got: Counter[str] = Counter()
        while time.monotonic() < deadline:
            with observer.lock:
                last = observer.statuses[-1] if observer.statuses else None
            got = _fusion_counts(last) if last else Counter()
            if got == hostile.fusion and recorder.stats()["invalid_by_reason"] == dict(hostile.recorder):
                break
            time.sleep(0.2)
        time.sleep(1.5)  # and poses keep flowing afterwards
        cams.stop.set()
        cams.join(5)
        for t in tokens:
            t.undeclare()
        assert fusion_thread.is_alive(), "the fusion loop died"
        assert service.counters["waiting_for_info"] == waiting_before + 1  # fz9, refused unread
        assert got == hostile.fusion, {"missing": hostile.fusion - got, "extra": got - hostile.fusion}
        rec_stats = recorder.stats()
        assert rec_stats["invalid_by_reason"] == dict(hostile.recorder), rec_stats["received"]
        assert len(rec_stats["invalid_by_topic"]) <= 256
        with observer.lock:
            poses = list(observer.poses)
            statuses = list(observer.statuses)
        assert statuses and all(len(s.cameras) <= M.MAX_CAMERAS for s in statuses)
        assert len(statuses[-1].cameras) == M.MAX_CAMERAS  # full, and not one more
        assert {"cam0", "cam1"} <= set(statuses[-1].cameras)
        assert not any(c.startswith(("fz", "fx")) for c in statuses[-1].cameras)
        # Poses kept flowing through the fuzz: no gap over 1 s, still tracking at the end.
        window = [t for t, _ in poses if t_start - 0.5 <= t <= t_end + 1.5]
        gaps = np.diff(window)
        assert len(window) > 10 and gaps.max() < 1.0, f"longest gap {gaps.max():.2f} s"
        after = [m for t, m in poses if t > t_end]
        assert sum(m.status == "tracking" for m in after) >= 5
        before = [(t, m) for t, m in poses if t < t_start]
        during = [(t, m) for t, m in poses if t_start <= t <= t_end + 1.5]

        def rate_p99(ps):
            span = ps[-1][0] - ps[0][0] if len(ps) > 1 else float("nan")
            lat = [(m.t_publish_ns - m.t_capture_ns) / 1e6 for _, m in ps]
            return (len(ps) - 1) / span, float(np.percentile(lat, 99))

        (r0, p0), (r1, p1) = rate_p99(before), rate_p99(during)
        print(f"fuzz: {hostile.sent} samples sent; poses {r0:.1f} Hz, p99 {p0:.0f} ms before; "
              f"{r1:.1f} Hz, p99 {p1:.0f} ms during")
    finally:
        if cams is not None:
            cams.stop.set()
        service.stop_event.set()
        if fusion_thread is not None:
            fusion_thread.join(5)
        recorder.stop(5)
        for s in reversed(sessions):
            s.close()


@pytest.mark.parametrize("chunk", BAD_CHUNKS)
def test_bad_key_chunks_are_unknown_keys_in_one_place(chunk: str) -> None:
    from common.keys import parse_stream_key

    with pytest.raises(ValueError):
        parse_stream_key(_k(f"cam/{chunk}/features"))
    assert parse_stream_key(_k("cam/cam0/features")).cam_id == "cam0"
    with pytest.raises(ValueError):
        parse_stream_key(_k("alive/cam/cam0"))  # carries no messages


def test_per_hand_keys_parse_and_bad_hand_chunks_are_unknown_keys() -> None:
    from common.keys import parse_stream_key

    for stream, kind in (("fusion/pose", "fusion_pose"), ("reference/pose", "reference_pose"),
                         ("gesture/event", "gesture_event"), ("gesture/state", "gesture_state")):
        bare, per_hand = parse_stream_key(_k(stream)), parse_stream_key(_k(f"{stream}/left"))
        assert bare.kind == per_hand.kind == kind
        assert (bare.hand_id, per_hand.hand_id) == (None, "left")
        for chunk in ("a b", "..", "x" * 65, "l/extra"):
            with pytest.raises(ValueError):
                parse_stream_key(_k(f"{stream}/{chunk}"))
    with pytest.raises(ValueError):
        parse_stream_key(_k("fusion/status/left"))  # status is one per fusion service
    assert keys.fusion_pose(RIG, "left").endswith("/fusion/pose/left")
    assert keys.fusion_pose_all(RIG).endswith("/fusion/pose/**")
