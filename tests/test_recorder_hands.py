"""Two hands through the recorder, its Foxglove view, `recorder info`, replay and handtrack-live.

Real Zenoh sessions on loopback carry pose and reference messages of two hands (the first
on the bare keys, the second on keys ending in its hand_id, docs/protocol.md "Hands") with
camera info and features of a synthetic 2-camera rig; an in-process Recorder writes a real
MCAP file, read back with the schemas stored in it; the recording is replayed into a
subscriber of every hand's key; a LiveServer is watched by a Foxglove WebSocket client.
The first hand is a right hand (hand_id "right"), the second a left one (hand_id and key
chunk "left", side "left"): with no --hand given, each is drawn with the shipped hand of its
side, so the left skeleton is the mirrored one; choosing models by hand_id is checked with
a smaller right hand.
"""

from __future__ import annotations

import json
import threading
import time
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import zenoh
from foxglove_ws import FoxgloveClient
from mcap.reader import make_reader
from mcap_checks import decode_protobuf, layout_panels_placed, read_messages, validate_json

from common import keys
from common.config import ConfigError, load_toml
from common.hand_model import HandModel, hand_from_dict, load_default_hand
from common.kinematics import POINT_BASE, POINT_J1, POINT_J2, POINT_TIP, forward_kinematics
from common.messages import GestureEventMsg, GestureStateMsg, PoseMsg, ReferencePoseMsg, decode
from common.transport import (
    QOS_BY_KIND,
    QoS,
    declare_publisher,
    find_free_tcp_port,
    loopback_config,
    open_session,
)
from services.live.server import LiveConfig, LiveServer
from services.recorder import cli
from services.recorder.mcapio import MSGPACK, inspect_file
from services.recorder.recorder import Recorder, RecorderConfig
from services.recorder.replay import ReplayOptions, replay
from services.recorder.synthetic import SyntheticRig
from services.recorder.view import HAND_PALETTES, MAX_HANDS, FoxgloveView, HandModels

RIG = "hands"
SECOND = "left"  # the second hand's hand_id, key chunk and side
STEPS = 20
FPS = 30


def _default_hand_data() -> dict:
    with resources.as_file(resources.files("common") / "data" / "default_hand.toml") as p:
        return load_toml(p)


def small_hand(hand_id: str = "small") -> HandModel:
    """A smaller right hand with palm markers 4 and 5, hand_id `hand_id`."""
    data = _default_hand_data()
    for f in data["finger"].values():
        f["link_lengths_m"] = [0.8 * x for x in f["link_lengths_m"]]
    for i, m in enumerate(data["palm_marker"]):
        m["id"] = 4 + i
    data["name"], data["hand_id"] = "small", hand_id
    return hand_from_dict(data, "<small hand>")


def poses_at(rig: SyntheticRig, i: int) -> tuple[np.ndarray, np.ndarray]:
    """The two hands' 26-vectors at step i: the second one 12 cm beside the first, bent differently."""
    first = rig.pose_at(i / FPS)
    second = rig.pose_at(i / FPS + 0.7)
    second[1] += 0.12
    return first, second


def messages_at(rig: SyntheticRig, i: int, t_ns: int) -> list[tuple[str, object]]:
    """(key, message): both hands' reference and fused pose of capture instant t_ns."""
    out = []
    for n, (hand_id, pose) in enumerate(zip(("right", SECOND), poses_at(rig, i), strict=True)):
        key_hand = None if n == 0 else SECOND
        out.append((keys.reference_pose(RIG, key_hand),
                    ReferencePoseMsg(t_ns, t_ns + 500_000, "world", pose, "synthetic", hand_id, hand_id)))
        fused = pose.copy()
        fused[6:] += 0.01 * (n + 1)
        out.append((keys.fusion_pose(RIG, key_hand), PoseMsg.from_pose_vector(
            fused, t_capture_ns=t_ns, t_publish_ns=t_ns + 20_000_000, mode="type2", frame_id="world", seq=i,
            status="tracking", cameras_used=("cam0", "cam1"), hand_id=hand_id, side=hand_id)))
        posture = ("fist", "open")[n]  # each hand its own posture
        out.append((keys.gesture_state(RIG, key_hand), GestureStateMsg(
            t_ns, t_ns + 25_000_000, i, posture, 0.9, 0 if n == 0 else 5, (float(n),) * 5, 0.1, False,
            hand_id)))
        if i == STEPS // 2:
            out.append((keys.gesture_event(RIG, key_hand), GestureEventMsg(
                t_ns, t_ns + 25_000_000, 0, ("wave", "swipe_left")[n], t_ns - 300_000_000, t_ns, 0.8, 0.3, 10,
                i - 9, i, hand_id)))
    return out


def skeleton_points(pose: np.ndarray, hand: HandModel) -> np.ndarray:
    fk = forward_kinematics(pose, hand)
    chain = fk.points_m[:, [POINT_BASE, POINT_J1, POINT_J2, POINT_TIP], :].reshape(20, 3)
    return np.concatenate([fk.root2parent[None, :3, 3], chain])


def sphere_centres(entity) -> np.ndarray:
    """(21, 3): the joint spheres of a skeleton entity (the 5 ring spheres follow them)."""
    return np.array([[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in entity.spheres[:21]])


class Pub:
    def __init__(self, session: zenoh.Session):
        self.session = session
        self.pubs: dict[str, object] = {}
        self.sent: dict[str, list[bytes]] = {}

    def put(self, key: str, msg) -> None:
        if key not in self.pubs:
            live = QOS_BY_KIND[keys.parse_key(key).kind]  # BLOCK: no sample lost in a burst
            self.pubs[key] = declare_publisher(self.session, key, QoS(zenoh.CongestionControl.BLOCK,
                                                                      live.priority, live.express))
        payload = msg.encode()
        self.pubs[key].put_payload(payload)
        self.sent.setdefault(key, []).append(payload)


def publish(pub: Pub, rig: SyntheticRig, *, features: bool) -> list[int]:
    """STEPS instants of both hands (and the cameras' info and features); their t_capture_ns."""
    t0 = time.time_ns()
    for cam in rig.cams:
        pub.put(keys.cam_info(RIG, cam.cam_id), rig.info(cam, t0))
    times = []
    for i in range(STEPS):
        t = t0 + int(i * 1e9 / FPS)
        times.append(t)
        if features:
            for cam in rig.cams:
                pub.put(keys.cam_features(RIG, cam.cam_id), rig.features(cam, poses_at(rig, i)[0], i, t))
        for key, msg in messages_at(rig, i, t):
            pub.put(key, msg)
        time.sleep(1 / FPS / 3)  # 3x real time: a burst the recorder takes, in a short test
    return times


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("hands") / "hands.mcap"
    port = find_free_tcp_port()
    rig = SyntheticRig()
    models = HandModels()  # no --hand: the shipped hand of each side
    with open_session(loopback_config(listen_port=port)) as zs, \
            open_session(loopback_config(connect_ports=[port])) as zp:
        # a long hold: on a loaded machine the writer may lag the 0.5 s default behind a frame's pose
        rec = Recorder(RecorderConfig(out=out, rig=RIG, fsync=False, annotation_hold_s=10.0), models)
        rec.start(zs)
        pub = Pub(zp)
        probe = declare_publisher(zp, keys.fusion_status(RIG))
        assert probe.wait_matching(10)
        probe.close()
        times = publish(pub, rig, features=True)
        # a first-hand message on the second hand's key: not that hand's stream
        bad = messages_at(rig, 0, times[-1] + 10**8)[1][1]
        zp.put(keys.fusion_pose(RIG, SECOND), bad.encode())
        deadline = time.monotonic() + 10
        n_sent = sum(map(len, pub.sent.values())) + 1
        while rec.received < n_sent and time.monotonic() < deadline:
            time.sleep(0.02)
        stats = rec.stop()
    return out, pub.sent, times, models, stats


def test_every_hand_key_is_recorded_raw_byte_for_byte(recording):
    out, sent, _, _, stats = recording
    raw: dict[str, list[bytes]] = {}
    for _, channel, message in read_messages(out):
        if channel.message_encoding == MSGPACK:
            raw.setdefault(channel.topic, []).append(message.data)
    for key in (keys.fusion_pose(RIG), keys.fusion_pose(RIG, SECOND), keys.reference_pose(RIG),
                keys.reference_pose(RIG, SECOND)):
        assert raw[key] == sent[key], key
    assert stats["invalid_by_reason"] == {"key_mismatch": 1}
    assert stats["invalid_by_topic"] == {keys.fusion_pose(RIG, SECOND): 1}
    assert stats["hands_by_topic"][keys.fusion_pose(RIG, SECOND)] == {
        "key_hand_id": SECOND, "hand_id": SECOND, "side": "left"}
    assert stats["hands_by_topic"][keys.fusion_pose(RIG)] == {"key_hand_id": None, "hand_id": "right",
                                                             "side": "right"}


def test_each_hand_has_its_skeleton_drawn_with_its_own_model(recording):
    out, sent, times, _, _ = recording
    right, left = load_default_hand("right"), load_default_hand("left")
    messages = read_messages(out)
    decoded = decode_protobuf(messages)
    entities: dict[str, list] = {}
    for _, upd in decoded["/hand/skeleton"]:
        for e in upd.entities:
            entities.setdefault(e.id, []).append(e)
    assert set(entities) == {"fused", "reference", f"fused/{SECOND}", f"reference/{SECOND}"}
    for entity_id, key, model in (("fused", keys.fusion_pose(RIG), right),
                                  (f"fused/{SECOND}", keys.fusion_pose(RIG, SECOND), left),
                                  (f"reference/{SECOND}", keys.reference_pose(RIG, SECOND), left)):
        got = entities[entity_id]
        assert len(got) == STEPS
        msgs = [decode(p) for p in sent[key]]
        for e, msg in zip(got, msgs, strict=True):
            pose = msg.to_pose_vector() if isinstance(msg, PoseMsg) else np.asarray(msg.pose)
            centres = sphere_centres(e)
            assert centres == pytest.approx(skeleton_points(pose, model), abs=1e-9)
        meta = {kv.key: kv.value for kv in got[0].metadata}
        side = "right" if entity_id == "fused" else "left"
        assert meta["side"] == side and meta["hand_id"] == side
    # the left skeleton is the mirror image of what the right model gives for the same angles:
    # in the root frame, y changes sign (docs/hand-model.md)
    pose2 = decode(sent[keys.fusion_pose(RIG, SECOND)][5]).to_pose_vector()
    pose2[:6] = 0.0
    mirrored = skeleton_points(pose2, right) * [1.0, -1.0, 1.0]
    assert skeleton_points(pose2, left) == pytest.approx(mirrored, abs=1e-9)
    assert not np.allclose(skeleton_points(pose2, left), skeleton_points(pose2, right), atol=5e-3)
    # told apart by colour: each hand's fused and reference colours are its own
    colours = {eid: (es[0].lines[0].color.r, es[0].lines[0].color.g, es[0].lines[0].color.b)
               for eid, es in entities.items()}
    assert len(set(colours.values())) == 4
    assert colours[f"fused/{SECOND}"] == pytest.approx(HAND_PALETTES[1][0]["tracking"][:3])
    # /tf: each hand's root in its own frame
    children = {tr.child_frame_id for _, m in decoded["/tf"] for tr in m.transforms}
    assert {"hand", "hand_reference", f"hand/{SECOND}", f"hand_reference/{SECOND}"} <= children
    # every camera image shows both hands' fused and reference models (4 bone line lists)
    for cam in ("cam0", "cam1"):
        anns = decoded[f"/{cam}/annotations"]
        assert len(anns) == STEPS
        for _, ann in anns[1:]:
            lines = [p for p in ann.points if p.type == p.LINE_LIST]
            assert len(lines) == 4
            texts = {t.text for t in ann.texts if t.text.startswith("fused")}
            assert texts == {"fused right: tracking", f"fused {SECOND}: tracking"}


def test_each_hand_has_its_joint_plots_errors_and_diagnostics(recording):
    out, sent, _, _, _ = recording
    docs = validate_json(read_messages(out))
    for key_hand, key in ((None, keys.fusion_pose(RIG)), (SECOND, keys.fusion_pose(RIG, SECOND))):
        suffix = "" if key_hand is None else f"/{key_hand}"
        joints = docs[f"/hand/joints{suffix}"]
        assert len(joints) == STEPS
        for d, p in zip(joints, sent[key], strict=True):
            assert d["joints_rad"] == pytest.approx(decode(p).joints_rad)
        assert len(docs[f"/hand/reference/joints{suffix}"]) == STEPS
        assert len(docs[f"/fusion/diagnostics{suffix}"]) == STEPS
        errors = docs[f"/hand/errors{suffix}"]
        assert len(errors) == STEPS  # each hand's pose matched its own reference
        offset = 0.01 if key_hand is None else 0.02  # messages_at's fused = reference + this
        assert [e["mean_abs_joint_error_rad"] for e in errors] == pytest.approx([offset] * STEPS, abs=1e-6)


def test_info_lists_both_hands(recording, capsys):
    out = recording[0]
    info = inspect_file(out)
    assert [(h["key_hand_id"], h["hand_id"], h["side"]) for h in info["hands"]] == [
        (None, "right", "right"), (SECOND, SECOND, "left")]
    assert info["hands"][1]["streams"] == {"fusion_pose": STEPS, "reference_pose": STEPS,
                                           "gesture_state": STEPS, "gesture_event": 1}
    assert cli.main(["info", str(out), "--no-verify"]) == 0
    text = capsys.readouterr().out
    assert "hands: 2" in text
    assert (f"key .../{SECOND}: hand_id {SECOND}, side left; fusion_pose {STEPS}, gesture_event 1, "
            f"gesture_state {STEPS}, reference_pose {STEPS}") in text


def test_replay_republishes_every_hand_key_as_recorded(recording):
    out, sent, *_ = recording
    port = find_free_tcp_port()
    got: dict[str, list[bytes]] = {}
    lock = threading.Lock()

    def on(sample):
        with lock:
            got.setdefault(str(sample.key_expr), []).append(sample.payload.to_bytes())

    with open_session(loopback_config(listen_port=port)) as zs, \
            open_session(loopback_config(connect_ports=[port])) as zp:
        subs = [zs.declare_subscriber(keys.fusion_pose_all(RIG), on),
                zs.declare_subscriber(keys.reference_pose_all(RIG), on)]
        n = replay(out, zp, ReplayOptions(rate=0.0, include_fusion=True, progress=False, wait_s=5.0))
        assert n > 4 * STEPS
        deadline = time.monotonic() + 5
        while sum(map(len, got.values())) < 4 * STEPS and time.monotonic() < deadline:
            time.sleep(0.02)
        for s in subs:
            s.undeclare()
    for key in (keys.fusion_pose(RIG), keys.fusion_pose(RIG, SECOND), keys.reference_pose(RIG),
                keys.reference_pose(RIG, SECOND)):
        assert got[key] == sent[key], key


def test_live_view_serves_both_skeletons():
    port = find_free_tcp_port()
    rig = SyntheticRig()
    server = LiveServer(LiveConfig(rig=RIG, port=0), HandModels.load(["right", "left"]))
    try:
        client = FoxgloveClient(f"ws://127.0.0.1:{server.port}")
        with open_session(loopback_config(listen_port=port)) as zs, \
                open_session(loopback_config(connect_ports=[port])) as zp:
            server.start(zs)
            pub = Pub(zp)
            probe = declare_publisher(zp, keys.fusion_status(RIG))
            assert probe.wait_matching(10)
            probe.close()
            # first a pose of each hand so the channels are advertised, then the subscribed run
            for key, msg in messages_at(rig, 0, time.time_ns()):
                pub.put(key, msg)
            wanted = ["/hand/skeleton", "/hand/joints", f"/hand/joints/{SECOND}", f"/hand/errors/{SECOND}"]
            assert client.wait_topics(wanted, timeout_s=10), sorted(client.channels)
            client.subscribe(wanted)
            time.sleep(0.3)
            publish(pub, rig, features=False)
            deadline = time.monotonic() + 10
            while len(client.messages(f"/hand/joints/{SECOND}")) < STEPS and time.monotonic() < deadline:
                time.sleep(0.05)
        ids = {e.id for r in client.messages("/hand/skeleton") for e in client.decode(r).entities}
        assert ids == {"fused", "reference", f"fused/{SECOND}", f"reference/{SECOND}"}
        second = [client.decode(r) for r in client.messages(f"/hand/joints/{SECOND}")]
        sent = [decode(p) for p in pub.sent[keys.fusion_pose(RIG, SECOND)]][-STEPS:]
        assert len(second) >= STEPS
        for d, m in zip(second[-STEPS:], sent, strict=True):
            assert d["joints_rad"] == pytest.approx(m.joints_rad)
        first = [client.decode(r) for r in client.messages("/hand/joints")]
        last = decode(pub.sent[keys.fusion_pose(RIG)][-1])
        assert first[-1]["joints_rad"] == pytest.approx(last.joints_rad)
        client.close()
    finally:
        server.stop()


def test_a_one_hand_stream_keeps_todays_names_and_colours():
    """No hand_id, no side, the bare key: the view of an older recording, unchanged."""
    rig = SyntheticRig()
    view = FoxgloveView(rig.hand)
    t = 1_000_000_000
    outs = view.on_message(rig.reference(rig.pose_at(0.0), t), t) + \
        view.on_message(rig.fused(rig.pose_at(0.0), 0, t), t)
    topics = {o.topic for o in outs}
    assert topics == {"/hand/skeleton", "/tf", "/hand/reference/joints", "/hand/joints",
                      "/fusion/diagnostics", "/hand/errors"}
    labels = {e.id: e.texts[0].text for o in outs if o.topic == "/hand/skeleton" for e in o.message.entities}
    assert labels == {"fused": "fused (tracking)", "reference": "reference"}
    assert view.fused[-1].hand is rig.hand


def test_hand_models_choose_by_hand_id_then_side_then_the_shipped_hand():
    right = SyntheticRig().hand
    small = small_hand()
    models = HandModels([right, small])
    assert models.model_for("small", "right") is small
    assert models.model_for("small", None) is small
    assert models.model_for("other", "right") is right  # the first given of its side
    assert models.model_for(None, None) is right  # says nothing: the first given
    left = models.model_for("left", "left")  # none given of that side: the shipped one
    assert left.side == "left" and sorted(left.palm_markers) == [2, 3]
    assert models.model_for("small", "left") is left  # hand_id of another side: by side
    assert HandModels().model_for(None, None).name == right.name  # nothing given: the shipped hand
    assert HandModels.load(["right", "left"]).model_for("left", "left").side == "left"
    with pytest.raises(ConfigError, match="hand_id"):
        HandModels.load(["left", "left"])


def test_a_view_draws_each_hand_with_the_model_of_its_hand_id():
    rig = SyntheticRig()
    small = small_hand()
    view = FoxgloveView(HandModels([rig.hand, small]))
    t = 1_000_000_000
    pose = rig.pose_at(0.3)
    msg = PoseMsg.from_pose_vector(pose, t_capture_ns=t, t_publish_ns=t, mode="type2", frame_id="world",
                                   seq=0, status="tracking", hand_id="small", side="right")
    outs = view.on_message(msg, t, "small")
    (entity,) = next(o for o in outs if o.topic == "/hand/skeleton").message.entities
    assert entity.id == "fused/small"
    centres = sphere_centres(entity)
    assert centres == pytest.approx(skeleton_points(pose, small), abs=1e-9)
    assert not np.allclose(centres, skeleton_points(pose, rig.hand), atol=5e-3)


def test_the_two_hand_layout_shows_topics_and_fields_the_recorder_writes(recording):
    layout_dir = Path(__file__).resolve().parents[1] / "deploy" / "foxglove"
    one = json.loads((layout_dir / "handtrack-layout.json").read_text())["configById"]
    layout = json.loads((layout_dir / "handtrack-layout-two-hands.json").read_text())
    panels = layout["configById"]
    with open(recording[0], "rb") as f:
        summary = make_reader(f).get_summary()
    written = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
    # the one-hand layout's panels are all there, showing the same topics (the first hand's)
    assert set(one) < set(panels)
    for k in one:
        assert panels[k].get("topicPath") == one[k].get("topicPath")
        paths = {p["value"] for p in panels[k].get("paths", [])}
        assert paths >= {p["value"] for p in one[k].get("paths", [])}
    assert {f"frame:hand/{SECOND}", f"frame:hand_reference/{SECOND}"} <= set(panels["3D!hand"]["transforms"])
    plotted = [p["value"] for k, v in panels.items() if k.startswith("Plot!") for p in v["paths"]]
    per_hand = [p for p in plotted if f"/{SECOND}." in p]
    assert {p.split(".")[0] for p in per_hand} == {
        f"{t}/{SECOND}" for t in ("/hand/joints", "/hand/reference/joints", "/hand/errors",
                                  "/fusion/diagnostics", "/gesture/state", "/gesture/event")}
    for path in per_hand:  # every plotted field of the second hand exists in its topic's JSON schema
        topic, *fields = path.split(".")
        if topic.startswith("/gesture/"):  # no gesture-service here; same schema as the first hand's
            continue
        node = json.loads(written[topic].data)
        for name in fields:
            node = node["properties"][name]
        assert "number" in node["type"] or node["type"] == "integer", path
    raw = {v["topicPath"] for k, v in panels.items() if k.startswith("RawMessages!")}
    assert {f"/gesture/state/{SECOND}", f"/gesture/event/{SECOND}"} <= raw
    assert layout_panels_placed(layout) == set(panels)


def test_each_hand_has_its_gesture_state_events_and_marker(recording):
    out = recording[0]
    messages = read_messages(out)
    docs = validate_json(messages)
    for suffix, posture, name in (("", "fist", "wave"), (f"/{SECOND}", "open", "swipe_left")):
        states = docs[f"/gesture/state{suffix}"]
        assert len(states) == STEPS and {d["posture"] for d in states} == {posture}
        assert [e["name"] for e in docs[f"/gesture/event{suffix}"]] == [name]
    markers = [e for _, upd in decode_protobuf(messages)["/gesture/marker"] for e in upd.entities]
    assert {e.id: e.texts[0].text.split()[0] for e in markers} == {"gesture": "wave",
                                                                  f"gesture/{SECOND}": "swipe_left"}


def test_hands_beyond_the_cap_are_counted_and_not_drawn():
    rig = SyntheticRig()
    view = FoxgloveView(rig.hand)
    t = 1_000_000_000
    drawn = []
    for k in range(MAX_HANDS + 2):  # a peer inventing hand keys
        outs = view.on_message(rig.fused(rig.pose_at(0.0), k, t), t, None if k == 0 else f"h{k}")
        drawn.append(bool(outs))
    assert drawn == [True] * MAX_HANDS + [False, False]
    assert len(view.hands) == MAX_HANDS and view.hands_over_cap == 2
