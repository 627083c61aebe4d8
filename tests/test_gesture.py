"""Gesture recognition: the recogniser on synthetic pose streams (sim/gestures.py), its
messages, the gesture set file, and gesture-service over real Zenoh with the recorder."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from common import keys
from common.hand_model import load_hand_model
from common.messages import GestureEventMsg, GestureStateMsg, MessageError, PoseMsg, decode
from common.transport import declare_publisher, find_free_tcp_port, loopback_config, open_session
from services.eval.gesture_eval import demos_from_scripts, score_events
from services.gesture.recogniser import (
    POSTURE_NAMES,
    GestureSet,
    Recogniser,
    RecogniserConfig,
    build_gesture_set,
    posture_costs,
)
from services.gesture.service import GestureService, default_gesture_set_path
from services.lifecycle import stop_processes
from sim.gestures import BUILTIN_KINDS, HAND_POSTURES, SEED_RANGES, GestureScript, frame_times_ns

ROOT = Path(__file__).resolve().parents[1]
HAND = load_hand_model()
T0 = 1_800_000_000_000_000_000
PERIOD = 33_333_333
TEST_SEED = SEED_RANGES["validation"].start + 50  # not the test range: that is for the held-out figure only


@pytest.fixture(scope="module")
def shipped() -> GestureSet:
    return GestureSet.load(default_gesture_set_path())


def _hold(posture: str, n: int = 10, noise_rad: float = 0.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.zeros((n, 26))
    poses[:, 6:] = HAND_POSTURES[posture] + rng.normal(0.0, noise_rad, (n, 20))
    return poses


def _run(rec: Recogniser, poses: np.ndarray, t0: int = T0):
    states, events = [], []
    for k, p in enumerate(poses):
        s, e = rec.step(t0 + k * PERIOD, p)
        states.append(s)
        events += e
    return states, events


# --- static postures ---------------------------------------------------------------------------------


@pytest.mark.parametrize("posture", [p for p in HAND_POSTURES if p != "tap"])
def test_each_static_posture_is_recognised_from_the_pose_alone(posture):
    states, events = _run(Recogniser(HAND), _hold(posture, 10, noise_rad=0.03, seed=hash(posture) % 100))
    assert [s.name for s in states[3:]] == [posture] * 7
    assert events == []  # a still hand makes no gesture
    counts = {"point": 1, "two": 2, "three": 3, "four": 4, "open": 5}
    assert states[-1].count == counts.get(posture, 0)
    assert states[-1].confidence > 0.5


def test_hysteresis_keeps_the_state_at_a_boundary():
    # Halfway between "point" and "two" (the middle finger half curled), jittered: the raw
    # nearest posture flickers, the reported state does not.
    a, b = HAND_POSTURES["point"], HAND_POSTURES["two"]
    rng = np.random.default_rng(3)
    rec = Recogniser(HAND)
    _run(rec, _hold("point", 5))
    poses = np.zeros((60, 26))
    w = 0.5 + rng.normal(0.0, 0.08, 60)
    poses[:, 6:] = a + (b - a) * w[:, None]
    states, _ = _run(rec, poses, T0 + 5 * PERIOD)
    flex, close = rec.features.fingers(poses[:, 6:])
    raw = np.argmin(posture_costs(flex, close, rec.config), axis=1)
    raw_changes = int(np.sum(raw[1:] != raw[:-1]))
    changes = sum(s.changed for s in states)
    assert raw_changes >= 10, raw_changes  # the test really sits on the boundary
    assert changes <= 1, [s.name for s in states]
    # Clearly over the boundary, it switches within switch_frames poses.
    states, _ = _run(rec, _hold("two", 4), T0 + 70 * PERIOD)
    assert states[rec.config.switch_frames - 1].name == "two"


def test_a_lost_hand_has_no_posture():
    rec = Recogniser(HAND)
    _run(rec, _hold("fist", 5))
    s, e = rec.step(T0 + 6 * PERIOD, np.zeros(26), tracked=False)
    assert s.name == "none" and e == []


# --- dynamic gestures -----------------------------------------------------------------------------------


def test_every_builtin_gesture_kind_is_recognised_with_the_shipped_set(shipped):
    script = GestureScript(HAND, TEST_SEED, BUILTIN_KINDS, n_instances=2 * len(BUILTIN_KINDS))
    t = frame_times_ns(script)
    rec = Recogniser(HAND, shipped)
    events = []
    for k in range(len(t)):
        events += rec.step(int(t[k]), script.pose(t[k]))[1]
    score = score_events(events, script.labels, BUILTIN_KINDS)
    assert score["instances"] == 26
    for kind in BUILTIN_KINDS:
        assert score["per_kind"][kind]["recall"] == 1.0, (kind, score["per_kind"][kind])
    # on the true poses pinch_drag and tap movements split in two at times (README): 0.954 on
    # the validation seed 1007
    assert score["precision"] >= 0.85, score["per_kind"]
    latency_ms = np.array(score["latency_ms"])
    assert np.all(latency_ms < 250), latency_ms  # after the true end: the rest that ends a movement


def test_a_user_gesture_from_five_demonstrations(shipped):
    config = RecogniserConfig()
    scripts = [GestureScript(HAND, 600 + i, ("check",), n_instances=1) for i in range(5)]
    demos = demos_from_scripts(HAND, scripts, config)
    assert len(demos["check"]) == 5
    test = GestureScript(HAND, TEST_SEED + 1, ("check", "swipe_left", "swipe_down"), n_instances=12)
    t = frame_times_ns(test)
    poses = test.pose(t)

    def run(gs):
        rec = Recogniser(HAND, gs)
        ev = []
        for k in range(len(t)):
            ev += rec.step(int(t[k]), poses[k])[1]
        return score_events(ev, test.labels, ("check", "swipe_left", "swipe_down"))

    before = run(shipped)
    assert before["per_kind"]["check"]["matched"] == 0  # not in the shipped set
    extended = GestureSet(dict(shipped.templates), dict(shipped.thresholds))
    added = build_gesture_set({"check": demos["check"]}, config)
    extended.templates.update(added.templates)
    extended.thresholds.update(added.thresholds)
    after = run(extended)
    assert after["per_kind"]["check"]["recall"] == 1.0, after["per_kind"]
    assert after["per_kind"]["swipe_left"]["recall"] == 1.0


def test_gesture_set_round_trip_and_bad_files(tmp_path, shipped):
    path = tmp_path / "g.json"
    shipped.save(path)
    again = GestureSet.load(path)
    assert again.names == shipped.names
    np.testing.assert_allclose(again.templates["wave"], shipped.templates["wave"], atol=1e-5)
    doc = json.loads(path.read_text())
    doc["gestures"]["wave"]["templates"] = [[[0.0] * 3]]
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="wave"):
        GestureSet.load(path)
    path.write_text("{}")
    with pytest.raises(ValueError, match="not a handtrack gesture set"):
        GestureSet.load(path)


# --- messages -------------------------------------------------------------------------------------------


def _event(**kw) -> GestureEventMsg:
    f = dict(t_capture_ns=T0 + 10, t_publish_ns=T0 + 20, seq=1, name="swipe_left", t_start_ns=T0 - 500,
             t_end_ns=T0, confidence=0.8, distance=0.01, n_poses=15, first_pose_seq=100, last_pose_seq=115)
    f.update(kw)
    return GestureEventMsg(**f)


def _state(**kw) -> GestureStateMsg:
    f = dict(t_capture_ns=T0, t_publish_ns=T0 + 5, pose_seq=7, posture="fist", confidence=0.9, count=0,
             flexion=(1.0, 1.0, 0.9, 1.0, 1.0), pinch=0.0, moving=False)
    f.update(kw)
    return GestureStateMsg(**f)


def test_gesture_messages_round_trip():
    for msg in (_event(), _state()):
        back = decode(msg.encode(), msg.TYPE)
        assert back == msg and type(back) is type(msg)
    assert keys.parse_stream_key(keys.gesture_event("r1")).kind == "gesture_event"
    assert keys.parse_stream_key(keys.gesture_state("r1")).kind == "gesture_state"


@pytest.mark.parametrize("field,value,reason", [
    ("name", "a b", "bad_field"), ("confidence", 1.5, "bad_field"), ("t_end_ns", T0 + 11, "bad_field"),
    ("n_poses", 0, "bad_field"), ("last_pose_seq", 99, "bad_field"), ("t_publish_ns", T0, "bad_time"),
])
def test_bad_gesture_events_are_dropped_with_a_reason(field, value, reason):
    wire = _event().to_wire()
    wire[field] = value
    with pytest.raises(MessageError) as exc:
        decode(msgpack.packb(wire, use_bin_type=True), "gesture_event")
    assert exc.value.reason.value == reason


@pytest.mark.parametrize("field,value", [("count", 6), ("flexion", [0.0] * 4), ("pinch", -0.1),
                                         ("moving", 1), ("posture", "")])
def test_bad_gesture_states_are_bad_field(field, value):
    wire = _state().to_wire()
    wire[field] = value
    with pytest.raises(MessageError) as exc:
        decode(msgpack.packb(wire, use_bin_type=True), "gesture_state")
    assert exc.value.reason.value == "bad_field"


def test_service_process_maps_poses_to_state_and_event_messages(shipped):
    svc = GestureService(Recogniser(HAND, shipped), "r")
    script = GestureScript(HAND, TEST_SEED + 2, ("swipe_right",), n_instances=1)
    t = frame_times_ns(script)
    events, states = [], []
    for k in range(len(t)):
        msg = PoseMsg.from_pose_vector(script.pose(t[k]), t_capture_ns=int(t[k]), t_publish_ns=int(t[k]) + 1,
                                       mode="type2", frame_id="world", seq=1000 + k, status="tracking")
        s, e = svc.process(msg)
        states.append(s)
        events += e
    assert [e.name for e in events] == ["swipe_right"]
    e = events[0]
    assert 1000 <= e.first_pose_seq < e.last_pose_seq < 1000 + len(t)
    assert all(s.posture == "open" for s in states[5:])
    assert any(s.moving for s in states)
    # an older pose than the last one is counted and skipped
    old = PoseMsg.from_pose_vector(script.pose(t[0]), t_capture_ns=int(t[0]), t_publish_ns=int(t[0]) + 1,
                                   mode="type2", frame_id="world", seq=1, status="tracking")
    assert svc.process(old) == (None, []) and svc.counters["reordered"] == 1


# --- over Zenoh, with the recorder -----------------------------------------------------------------------


def test_gesture_service_on_zenoh_and_the_recorder_records_its_topics(tmp_path):
    from services.recorder.mcapio import read_all_messages

    rig = "gtest"
    port = find_free_tcp_port()
    common = ["--no-multicast-scouting", "--rig-name", rig, "--log-level", "WARNING",
              "--connect", f"tcp/127.0.0.1:{port}"]
    out = tmp_path / "g.mcap"
    received: dict[str, list] = {"event": [], "state": []}
    lock = threading.Lock()

    def on_sample(sample):
        msg = decode(sample.payload.to_bytes())
        with lock:
            received[str(sample.key_expr).rsplit("/", 1)[1]].append(msg)

    script = GestureScript(HAND, TEST_SEED + 3, ("swipe_left", "grab", "release"), n_instances=3)
    t_rel = frame_times_ns(script) - script.t0_ns
    procs = []
    with open_session(loopback_config(listen_port=port)) as session:
        session.declare_subscriber(f"handtrack/{rig}/gesture/*", on_sample)
        procs.append(subprocess.Popen([sys.executable, "-m", "services.gesture.service", *common],
                                      cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        procs.append(subprocess.Popen([sys.executable, "-m", "services.recorder", "--out", str(out), *common],
                                      cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        pub = declare_publisher(session, keys.fusion_pose(rig))
        try:
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:  # the service and the recorder both subscribed
                if pub.wait_matching(0.2) and len(list(session.liveliness().get(f"handtrack/{rig}/**"))) >= 0:
                    break
            time.sleep(1.5)  # the recorder subscribes a moment after the service
            start = time.time_ns()
            for k, dt in enumerate(t_rel):
                t_cap = start + int(dt)
                while time.time_ns() < t_cap:
                    time.sleep(0.002)
                pose = script.pose(script.t0_ns + int(dt))
                pub.put(PoseMsg.from_pose_vector(pose, t_capture_ns=t_cap, t_publish_ns=time.time_ns(),
                                                 mode="type2", frame_id="world", seq=k, status="tracking"))
            time.sleep(1.0)
        finally:
            codes = stop_processes(procs)
    assert all(c == 0 for c in codes.values()), (codes, [p.stderr.read() for p in procs])
    with lock:
        names = [e.name for e in received["event"]]
        n_states = len(received["state"])
    assert names == [k for k, _, _ in script.labels], names
    assert sorted(names) == ["grab", "release", "swipe_left"]
    assert n_states >= 0.9 * len(t_rel)
    topics: dict[str, int] = {}
    schemas = {}
    for schema, channel, _m in read_all_messages(out):
        topics[channel.topic] = topics.get(channel.topic, 0) + 1
        schemas[channel.topic] = schema
    # the layout's gesture panels show topics and fields this recording has
    panels = json.loads((ROOT / "deploy" / "foxglove" / "handtrack-layout.json").read_text())["configById"]
    assert schemas["/gesture/marker"].name == "foxglove.SceneUpdate"
    assert "/gesture/marker" in panels["3D!hand"]["topics"]
    gesture_paths = [p["value"] for k, v in panels.items() if k.startswith("Plot!") for p in v["paths"]
                     if p["value"].startswith("/gesture/")]
    assert any(p.startswith("/gesture/event.") for p in gesture_paths)
    for path in gesture_paths:
        topic, *fields = path.split(".")
        node = json.loads(schemas[topic].data)
        for name in fields:
            node = node["properties"][name]
        assert "number" in node["type"] or node["type"] == "integer", path
    assert {panels[k]["topicPath"] for k in panels if k.startswith("RawMessages!gesture")} == {
        "/gesture/state", "/gesture/event"}
    # demonstrations from the recording and a labels CSV (seconds from its first pose)
    from services.gesture import cli as gcli

    labels = tmp_path / "labels.csv"
    labels.write_text("name,t_start,t_end\n" + "".join(
        f"{k},{(a - script.t0_ns) / 1e9:.3f},{(b - script.t0_ns) / 1e9:.3f}\n" for k, a, b in script.labels))
    assert gcli.main(["record", "grab", "--recording", str(out), "--labels", str(labels),
                      "--out", str(tmp_path / "demos")]) == 0
    name, feats = gcli.load_demos(tmp_path / "demos" / "grab.npz")
    assert name == "grab" and feats.shape == (1, RecogniserConfig().n_samples, 9)
    assert gcli.main(["record", "tap", "--recording", str(out), "--labels", str(labels),
                      "--out", str(tmp_path / "demos")]) == 2  # no range labelled tap
    assert topics.get(f"handtrack/{rig}/gesture/event") == 3
    assert topics.get(f"handtrack/{rig}/gesture/state", 0) >= 0.8 * len(t_rel)
    assert topics.get("/gesture/event") == 3 and topics.get("/gesture/marker") == 3
    assert topics.get("/gesture/state", 0) >= 0.8 * len(t_rel)


def test_closing_a_movement_in_stages_gives_the_one_shot_result(shipped):
    # The per-pose path spreads the matching over the rest poses; the events must be what
    # classify() says of the same segment features (segments_of cuts them the same way).
    from services.gesture.recogniser import (
        DTWRun,
        PoseFeatures,
        classify,
        dtw_distances,
        segments_of,
    )

    config = RecogniserConfig()
    script = GestureScript(HAND, TEST_SEED + 4, BUILTIN_KINDS, n_instances=len(BUILTIN_KINDS))
    t = frame_times_ns(script)
    poses = script.pose(t)
    rec = Recogniser(HAND, shipped, config)
    events = [e for k in range(len(t)) for e in rec.step(int(t[k]), poses[k])[1]]
    segs = segments_of(HAND, t, poses, config)
    expected = [(a, b, classify(f, shipped, config)) for a, b, f in segs]
    expected = [(a, b, r) for a, b, r in expected if r[0] is not None]
    assert len(events) == len(expected) >= len(BUILTIN_KINDS) - 1
    for e, (a, b, (name, dist, conf, _)) in zip(events, expected, strict=True):
        assert (e.name, e.t_start_ns, e.t_end_ns) == (name, a, b)
        assert e.distance == pytest.approx(dist, rel=1e-9) and e.confidence == pytest.approx(conf, rel=1e-9)
    # the DTW in pieces, the one-pose features
    rng = np.random.default_rng(5)
    q, tmpl = rng.normal(size=(16, 9)), rng.normal(size=(7, 16, 9))
    run = DTWRun(q, tmpl, 4)
    run.advance(5)
    with pytest.raises(RuntimeError):
        run.result()
    run.advance(20)
    np.testing.assert_allclose(run.result(), dtw_distances(q, tmpl, 4))
    feats = PoseFeatures(HAND, config)
    angles = rng.uniform(-0.2, 1.5, (20, 20))
    flex, close = feats.fingers(angles)
    for k in range(len(angles)):
        f1, c1 = feats.fingers_one(angles[k])
        np.testing.assert_allclose(f1, flex[k], atol=1e-12)
        assert c1 == pytest.approx(close[k], abs=1e-12)


def _pose_msg(script, t_ns, seq, t_capture_ns=None, **kw):
    return PoseMsg.from_pose_vector(script.pose(t_ns), t_capture_ns=t_capture_ns or int(t_ns),
                                    t_publish_ns=(t_capture_ns or int(t_ns)) + 1, mode="type2",
                                    frame_id="world", seq=seq, status="tracking", **kw)


def test_a_left_hand_gesture_means_the_same_world_direction(shipped):
    # Trajectories are matched in the world frame: a left hand moving towards +x makes
    # swipe_right, as a right hand does; a left fist is a fist (mirrored angles, same flexion).
    svc = GestureService(Recogniser(HAND, shipped), "r")
    script = GestureScript(HAND, TEST_SEED + 5, ("swipe_right", "swipe_left", "circle_cw"), n_instances=3)
    t = frame_times_ns(script)
    events, states = [], []
    for k in range(len(t)):
        s, e = svc.process(_pose_msg(script, t[k], k, hand_id="left", side="left"), "left")
        states.append(s)
        events += e
    assert [e.name for e in events] == [k for k, _, _ in script.labels]
    assert all(e.hand_id == "left" for e in events) and all(s.hand_id == "left" for s in states)
    assert set(svc.hands) == {None, "left"} and svc.hands[None].recogniser.counters["poses"] == 0
    fist = np.zeros(26)
    fist[6:] = HAND_POSTURES["fist"]
    for k in range(4):
        s, _ = svc.process(PoseMsg.from_pose_vector(fist, t_capture_ns=int(t[-1]) + (k + 1) * PERIOD,
                                                    t_publish_ns=int(t[-1]) + (k + 1) * PERIOD + 1,
                                                    mode="type2", frame_id="world", seq=10_000 + k,
                                                    status="tracking", hand_id="left", side="left"), "left")
    assert s.posture == "fist"


def test_a_service_behind_the_stream_drops_the_oldest_poses_and_counts_them(shipped):
    from services.gesture.service import QUEUE_POSES

    svc = GestureService(Recogniser(HAND, shipped), "r")
    script = GestureScript(HAND, TEST_SEED + 2, ("swipe_right", "swipe_left"), n_instances=4)
    t = frame_times_ns(script)[: QUEUE_POSES + 40]
    assert len(t) == QUEUE_POSES + 40
    for k in range(len(t)):  # the Zenoh callback only enqueues: it never waits for the recogniser
        svc.on_pose(keys.fusion_pose("r", "left" if k % 2 else None), _pose_msg(script, t[k], k))
    assert len(svc.queue) == QUEUE_POSES and svc.counters["queue_overflow"] == 40
    assert svc.queue[0][1].seq == 40 and {h for h, _ in svc.queue} == {None, "left"}


def test_two_hands_over_zenoh_each_on_its_own_keys(shipped):
    # Two pose streams in (the first hand on the bare key, "left" on fusion/pose/left), two
    # state and event streams out, each with its hand's id and only its hand's gestures.
    rig = "g2hands"
    port = find_free_tcp_port()
    common = ["--no-multicast-scouting", "--rig-name", rig, "--log-level", "WARNING",
              "--connect", f"tcp/127.0.0.1:{port}"]
    streams = {None: GestureScript(HAND, TEST_SEED + 6, ("swipe_left", "grab", "release"), n_instances=3),
               "left": GestureScript(HAND, TEST_SEED + 7, ("swipe_up", "tap", "push"), n_instances=3)}
    hand_ids = {None: "right", "left": "left"}
    seq0 = {None: 0, "left": 50_000}
    received: dict[str, list] = {}
    lock = threading.Lock()

    def on_sample(sample):
        msg = decode(sample.payload.to_bytes())
        with lock:
            received.setdefault(str(sample.key_expr), []).append(msg)

    with open_session(loopback_config(listen_port=port)) as session:
        session.declare_subscriber(f"handtrack/{rig}/gesture/**", on_sample)
        proc = subprocess.Popen([sys.executable, "-m", "services.gesture.service", *common],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        pubs = {h: declare_publisher(session, keys.fusion_pose(rig, h)) for h in streams}
        sent = {h: 0 for h in streams}
        try:
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and not all(p.wait_matching(0.2) for p in pubs.values()):
                pass
            times = {h: frame_times_ns(sc) - sc.t0_ns for h, sc in streams.items()}
            n = max(len(v) for v in times.values())
            start = time.time_ns()
            for k in range(n):
                t_cap = start + k * PERIOD
                while time.time_ns() < t_cap:
                    time.sleep(0.002)
                for h, sc in streams.items():
                    if k < len(times[h]):
                        pubs[h].put(_pose_msg(sc, sc.t0_ns + int(times[h][k]), seq0[h] + k, t_cap,
                                              hand_id=hand_ids[h], side=hand_ids[h]))
                        sent[h] += 1
            time.sleep(1.0)
        finally:
            codes = stop_processes([proc])
    assert all(c == 0 for c in codes.values()), (codes, proc.stderr.read())
    for h, sc in streams.items():
        state_key, event_key = keys.gesture_state(rig, h), keys.gesture_event(rig, h)
        with lock:
            states, events = list(received.get(state_key, [])), list(received.get(event_key, []))
        assert [e.name for e in events] == [k for k, _, _ in sc.labels], (h, [e.name for e in events])
        assert all(e.hand_id == hand_ids[h] for e in events)
        assert len(states) >= 0.9 * sent[h], (h, len(states), sent[h])
        assert all(s.hand_id == hand_ids[h] for s in states)
        assert all(seq0[h] <= s.pose_seq < seq0[h] + sent[h] for s in states)  # no cross-talk
        assert all(seq0[h] <= e.first_pose_seq <= e.last_pose_seq < seq0[h] + sent[h] for e in events)
    assert set(received) == {keys.gesture_state(rig, h) for h in streams} | {
        keys.gesture_event(rig, h) for h in streams}


def test_posture_names_cover_the_issue():
    for name in ("open", "fist", "point", "pinch", "ok", "thumbs_up", "two", "three", "four"):
        assert name in POSTURE_NAMES


def test_protocol_md_gesture_example_reads_real_messages():
    import re

    text = (ROOT / "docs" / "protocol.md").read_text()
    match = re.search(r"<!-- test: exec gesture[^>]*-->\s*```python\n(.*?)```", text, re.S)
    assert match, "docs/protocol.md lost its gesture example block"
    ns: dict = {"msgpack": msgpack}
    exec(compile(match.group(1), "protocol.md gesture block", "exec"), ns)  # our own, versioned doc
    assert ns["read_gesture_event"](_event().encode()) == ("swipe_left", T0 - 500, T0, 0.8)
    assert ns["read_gesture_state"](_state(posture="two", count=2).encode()) == ("two", 2, 0.9)
    with pytest.raises(ValueError, match="gesture_event"):
        ns["read_gesture_event"](_state().encode())
