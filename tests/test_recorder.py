"""The recorder over real Zenoh on loopback, writing and reading real MCAP files.

A recorder subprocess (`python -m services.recorder`) records synthetic handtrack traffic
(real JPEG frames, features, camera info with extrinsics, reference and fused poses,
status, plus garbage) published from this process; the file is read back with the mcap
reader: protobuf messages are decoded with the schema stored in the file, JSON messages
validated against their stored JSON schema, raw msgpack messages compared byte for byte.
"""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_checks import decode_protobuf, layout_panels_placed, read_messages, validate_json

from common import keys
from common.transport import (
    QOS_BY_KIND,
    QoS,
    declare_publisher,
    find_free_tcp_port,
    loopback_config,
    open_session,
)
from services.recorder import cli
from services.recorder.jsonschemas import SCHEMAS
from services.recorder.mcapio import McapSink
from services.recorder.recorder import Recorder, RecorderConfig
from services.recorder.replay import ReplayOptions, replay
from services.recorder.synthetic import SyntheticRig
from services.recorder.view import FOXGLOVE_PIXEL_OFFSET, FoxgloveView

RIG = "rtest"
ROOT = Path(__file__).resolve().parents[1]
FPS = 30
STEPS = 45  # 1.5 s of a 2-camera rig at 30 fps


def _recorder_proc(out: Path, port: int, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "services.recorder", "--out", str(out), "--listen", f"tcp/127.0.0.1:{port}",
           "--no-multicast-scouting", "--rig-name", RIG, "--log-level", "WARNING", *extra]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


class Publisher:
    """Publishes handtrack messages and remembers every payload sent.

    Priorities as live, but congestion control BLOCK: these tests check that the recorder keeps
    everything it receives, so Zenoh itself must not drop a sample under a momentary burst.
    """

    def __init__(self, session: zenoh.Session):
        self.session = session
        self.pubs: dict[str, object] = {}
        self.sent: list[tuple[str, bytes, float]] = []  # key, payload, time.monotonic()

    def put(self, key: str, msg) -> None:
        if key not in self.pubs:
            live = QOS_BY_KIND[keys.parse_key(key).kind]
            self.pubs[key] = declare_publisher(self.session, key, QoS(zenoh.CongestionControl.BLOCK,
                                                                      live.priority, live.express))
        payload = msg.encode()
        self.pubs[key].put_payload(payload)
        self.sent.append((key, payload, time.monotonic()))

    def wait_recorder(self, timeout_s: float = 20.0) -> None:
        probe = declare_publisher(self.session, keys.fusion_status(RIG))
        assert probe.wait_matching(timeout_s), "the recorder never subscribed"
        probe.close()

    def by_key(self) -> dict[str, list[bytes]]:
        out: dict[str, list[bytes]] = defaultdict(list)
        for key, payload, _ in self.sent:
            out[key].append(payload)
        return out


def _publish_session(pub: Publisher, rig: SyntheticRig, steps: int, fps: float, garbage: bool) -> None:
    t0 = time.time_ns()
    start = time.monotonic()
    for cam in rig.cams:
        pub.put(keys.cam_info(RIG, cam.cam_id), rig.info(cam, t0))
    for i in range(steps):
        t_cap = t0 + int(i * 1e9 / fps)
        pose = rig.pose_at(i / fps)
        for cam in rig.cams:
            pub.put(keys.cam_frame(RIG, cam.cam_id), rig.frame(cam, i, t_cap))
            pub.put(keys.cam_features(RIG, cam.cam_id), rig.features(cam, pose, i, t_cap))
        pub.put(keys.reference_pose(RIG), rig.reference(pose, t_cap))
        pub.put(keys.fusion_pose(RIG), rig.fused(pose, i, t_cap))
        if i % 15 == 0:
            pub.put(keys.fusion_status(RIG), rig.status(time.time_ns(), i))
        if garbage and i == 10:
            feats = keys.cam_features(RIG, "cam0")
            pub.session.put(feats, b"\x00 this is not msgpack")  # not_msgpack
            pub.session.put(feats, rig.status(time.time_ns(), 0).encode())  # wrong_type
            pub.session.put(feats, rig.features(rig.cams[1], pose, i, t_cap).encode())  # key_mismatch
        delay = start + (i + 1) / fps - time.monotonic()
        if delay > 0:
            time.sleep(delay)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A 2-camera recording made by a recorder subprocess stopped with SIGTERM."""
    out = tmp_path_factory.mktemp("rec") / "capture.mcap"
    port = find_free_tcp_port()
    proc = _recorder_proc(out, port)
    rig = SyntheticRig(2)
    try:
        with open_session(loopback_config(connect_ports=[port])) as session:
            pub = Publisher(session)
            pub.wait_recorder()
            _publish_session(pub, rig, STEPS, FPS, garbage=True)
            time.sleep(0.5)  # let the last samples reach the recorder before it is told to stop
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    return {"path": out, "pub": pub, "rig": rig, "stderr": stderr}


_read = read_messages


def _run_cli(argv, capsys) -> tuple[int, str, str]:
    rc = cli.main(argv)
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


# --- recording over Zenoh ---------------------------------------------------------------------


def test_sigterm_keeps_every_raw_message_byte_identical(recording):
    published = recording["pub"].by_key()
    recorded: dict[str, list[bytes]] = defaultdict(list)
    for schema, channel, message in _read(recording["path"], file_order=True):
        if channel.message_encoding == "msgpack":
            kind = keys.parse_key(channel.topic).kind.value
            assert schema.name.startswith("handtrack.") and schema.encoding == "" and schema.data == b""
            assert kind.split("_")[-1] in schema.name or schema.name == "handtrack.camera_info"
            recorded[channel.topic].append(bytes(message.data))
    assert set(recorded) == set(published)
    for key, payloads in published.items():
        assert recorded[key] == payloads, key  # all of them, in order, byte for byte (no garbage)


def test_protobuf_views_decode_with_the_schema_stored_in_the_file(recording):
    rig = recording["rig"]
    decoded = decode_protobuf(_read(recording["path"]))
    expected = {"/cam0/image": "foxglove.CompressedImage", "/cam0/annotations": "foxglove.ImageAnnotations",
                "/cam0/calibration": "foxglove.CameraCalibration", "/cam1/image": "foxglove.CompressedImage",
                "/hand/skeleton": "foxglove.SceneUpdate", "/tf": "foxglove.FrameTransforms"}
    for topic, name in expected.items():
        assert decoded[topic], topic
        assert decoded[topic][0][1].DESCRIPTOR.full_name == name
    frames = {k: v for k, v in recording["pub"].by_key().items() if k.endswith("/frame")}
    for cam in rig.cams:
        images = decoded[f"/{cam.cam_id}/image"]
        anns = decoded[f"/{cam.cam_id}/annotations"]
        assert len(images) == STEPS and len(anns) == STEPS
        assert [bytes(img.data) for _, img in images] == [
            bytes(msgpack.unpackb(p)["data"]) for p in frames[keys.cam_frame(RIG, cam.cam_id)]]
        # image and annotations of one frame share its t_capture_ns as log time and stamp
        assert [t for t, _ in images] == [t for t, _ in anns]
        assert all(img.timestamp.ToNanoseconds() == t and img.format == "jpeg" for t, img in images)
        last = anns[-1][1]
        assert any(p.type == p.LINE_LOOP and len(p.points) == 4 for p in last.points)  # marker corners
        assert last.circles  # fingertip candidates
        models = [p for p in last.points if p.type == p.LINE_LIST]
        assert len(models) == 2  # the reference and the fused model, projected into this camera
        calib = decoded[f"/{cam.cam_id}/calibration"][-1][1]
        assert list(calib.K) == pytest.approx(cam.K.ravel().tolist())
        assert calib.distortion_model == "plumb_bob" and calib.width == 640
    world_to_cam = {}
    for _, tfs in decoded["/tf"]:
        for tr in tfs.transforms:
            if tr.parent_frame_id == "world" and tr.child_frame_id.startswith("cam"):
                world_to_cam[tr.child_frame_id] = [tr.translation.x, tr.translation.y, tr.translation.z]
    for cam in rig.cams:
        assert world_to_cam[cam.cam_id] == pytest.approx(cam.cam2world[:3, 3].tolist())
    entities = {e.id for _, upd in decoded["/hand/skeleton"] for e in upd.entities}
    assert entities == {"fused", "reference"}
    fused = next(e for _, upd in decoded["/hand/skeleton"] for e in upd.entities if e.id == "fused")
    assert fused.frame_id == "world" and len(fused.spheres) == 21 + 5 and fused.lines


def test_json_channels_validate_against_their_stored_json_schema(recording):
    seen = validate_json(_read(recording["path"]))
    for topic in ("/hand/joints", "/hand/reference/joints", "/hand/errors", "/fusion/status",
                  "/fusion/diagnostics", "/cam0/diagnostics", "/recorder/stats"):
        assert seen[topic], topic
    errors = seen["/hand/errors"]
    assert len(errors) == STEPS  # every fused pose matched its reference by t_capture_ns
    assert max(e["max_abs_joint_error_rad"] for e in errors) <= 0.021
    assert max(e["root_rotation_error_rad"] for e in errors) < 1e-6
    assert max(e["root_position_error_m"] for e in errors) < 1e-9


def test_garbage_is_counted_as_invalid_and_the_recorder_keeps_running(recording, capsys):
    rc, out, _ = _run_cli(["info", str(recording["path"]), "--json"], capsys)
    assert rc == 0
    stats = json.loads(out)["recorder_stats"]
    assert stats["invalid_by_reason"] == {"key_mismatch": 1, "not_msgpack": 1, "wrong_type": 1}
    assert stats["invalid_by_topic"] == {keys.cam_features(RIG, "cam0"): 3}
    assert stats["dropped"] == 0 and stats["recorded"] == len(recording["pub"].sent)
    assert "not recorded: invalid sample" in recording["stderr"]


def test_info_prints_topics_counts_duration_rates_and_drops(recording, capsys):
    rc, out, _ = _run_cli(["info", str(recording["path"])], capsys)
    assert rc == 0
    assert "finished MCAP" in out and "duration" in out
    line = next(ln for ln in out.splitlines() if ln.strip().startswith(keys.cam_frame(RIG, "cam0")))
    count, rate = line.split()[-2:]
    assert int(count) == STEPS and 20 < float(rate) < 40
    assert "dropped 0 (write queue full), invalid 3" in out


# --- replay --------------------------------------------------------------------------------------


def test_replay_reproduces_the_raw_streams_in_order_with_their_timing(recording):
    port = find_free_tcp_port()
    got: list[tuple[str, bytes, float]] = []
    with open_session(loopback_config(listen_port=port)) as session:
        session.declare_subscriber(f"handtrack/{RIG}/**",
                                   lambda s: got.append((str(s.key_expr), s.payload.to_bytes(),
                                                         time.monotonic())))
        proc = subprocess.run(
            [sys.executable, "-m", "services.recorder", "replay", str(recording["path"]), "--rate", "4",
             "--connect", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting"],
            cwd=ROOT, capture_output=True, text=True, timeout=60)
        time.sleep(0.2)
    assert proc.returncode == 0, proc.stderr
    assert "replay" in proc.stderr and "msg" in proc.stderr  # tqdm progress
    raw = [(ch.topic, bytes(m.data), m.log_time) for _, ch, m in _read(recording["path"])
           if ch.message_encoding == "msgpack"]
    expected = [r for r in raw if "/fusion/" not in r[0]]  # fusion outputs are not replayed by default
    assert {k for k, _, _ in got} == {k for k, _, _ in expected}
    # First each camera's first info message (a fresh fusion learns every camera before any
    # frame), then the recorded streams.
    first_info = {}
    for k, p, _ in expected:
        if k.endswith("/info"):
            first_info.setdefault(k, p)
    assert first_info and {(k, p) for k, p, _ in got[:len(first_info)]} == set(first_info.items())
    got = got[len(first_info):]
    by_key_got, by_key_exp = defaultdict(list), defaultdict(list)
    for k, p, _ in got:
        by_key_got[k].append(p)
    for k, p, _ in expected:
        by_key_exp[k].append(p)
    assert by_key_got == by_key_exp  # every stream complete and in order, byte for byte
    # timing: arrival offsets follow the recorded offsets divided by the rate
    arrival = {(k, p): t for k, p, t in got}
    t0_log, t0_arr = expected[0][2], arrival[(expected[0][0], expected[0][1])]
    dev = np.array([(arrival[(k, p)] - t0_arr) - (lt - t0_log) / 1e9 / 4 for k, p, lt in expected])
    span_s = (expected[-1][2] - t0_log) / 1e9 / 4
    assert span_s > 0.3
    assert np.median(np.abs(dev)) < 0.03 and np.percentile(np.abs(dev), 95) < 0.1, (span_s, dev.max())


def test_replay_include_fusion_topic_filter_and_rig_rename_in_process(recording):
    port = find_free_tcp_port()
    got: list[str] = []
    with open_session(loopback_config(listen_port=port)) as sub_session, \
            open_session(loopback_config(connect_ports=[port])) as pub_session:
        sub_session.declare_subscriber("handtrack/**", lambda s: got.append(str(s.key_expr)))
        opts = ReplayOptions(rate=0.0, include_fusion=True, topics=(f"handtrack/{RIG}/fusion/**",),
                             as_rig="copy", progress=False)
        sent = replay(recording["path"], pub_session, opts)
        time.sleep(0.2)
    n_fusion = sum(1 for k, _, _ in recording["pub"].sent if "/fusion/" in k)
    assert sent == n_fusion and len(got) == n_fusion
    assert set(got) == {keys.fusion_pose("copy"), keys.fusion_status("copy")}


# --- crash safety ------------------------------------------------------------------------------------


def test_sigkill_then_recover_keeps_all_but_the_last_second(tmp_path, capsys):
    out = tmp_path / "killed.mcap"
    port = find_free_tcp_port()
    proc = _recorder_proc(out, port)
    rig = SyntheticRig(1)
    try:
        with open_session(loopback_config(connect_ports=[port])) as session:
            pub = Publisher(session)
            pub.wait_recorder()
            start = time.monotonic()
            i = 0
            while time.monotonic() - start < 2.6:
                t_cap = time.time_ns()
                pose = rig.pose_at(i / 60)
                cam = rig.cams[0]
                if i % 2 == 0:
                    pub.put(keys.cam_frame(RIG, cam.cam_id), rig.frame(cam, i, t_cap))
                pub.put(keys.cam_features(RIG, cam.cam_id), rig.features(cam, pose, i, t_cap))
                pub.put(keys.fusion_pose(RIG), rig.fused(pose, i, t_cap))
                i += 1
                time.sleep(1 / 60)
            killed_at = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL

    rc, _, err = _run_cli(["info", str(out)], capsys)
    assert rc == 1 and "not a finished MCAP file" in err and "recorder recover" in err

    fixed = tmp_path / "fixed.mcap"
    rc, stdout, _ = _run_cli(["recover", str(out), str(fixed)], capsys)
    assert rc == 0 and "recovered" in stdout
    recovered: dict[str, list[bytes]] = defaultdict(list)
    for _, ch, m in _read(fixed, file_order=True):
        if ch.message_encoding == "msgpack":
            recovered[ch.topic].append(bytes(m.data))
    for key, payloads in pub.by_key().items():
        assert recovered[key] == payloads[:len(recovered[key])], key  # a prefix, byte for byte
    old = [(k, p) for k, p, t in pub.sent if t < killed_at - 1.0]
    kept = {(k, p) for k, ps in recovered.items() for p in ps}
    missing = [k for k, p in old if (k, p) not in kept]
    assert not missing, f"{len(missing)} messages older than 1 s lost"
    assert sum(len(v) for v in recovered.values()) > 0.4 * len(pub.sent)

    rc, info_out, _ = _run_cli(["info", str(fixed), "--json"], capsys)
    info = json.loads(info_out)
    assert rc == 0 and info["recovered"] and info["recorder_stats"]["dropped"] == 0


def test_bad_files_give_clear_errors(recording, tmp_path, capsys):
    rc, _, err = _run_cli(["info", str(tmp_path / "nope.mcap")], capsys)
    assert rc == 2 and "no such file" in err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(random.Random(0).randbytes(5000))
    rc, _, err = _run_cli(["info", str(junk)], capsys)
    assert rc == 1 and "not an MCAP file" in err
    rc, _, err = _run_cli(["recover", str(junk), str(tmp_path / "out.mcap")], capsys)
    assert rc == 1 and "not an MCAP file" in err
    data = recording["path"].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    rc, _, err = _run_cli(["info", str(cut)], capsys)
    assert rc == 1 and "truncated" in err and "recorder recover" in err
    rc, _, _ = _run_cli(["replay", str(cut), "--no-progress"], capsys)
    assert rc == 1
    # a corrupt chunk in a finished file: `info --verify` reports it, `recover` skips it
    with open(recording["path"], "rb") as f:
        chunk_offsets = [ci.chunk_start_offset for ci in make_reader(f).get_summary().chunk_indexes]
    bad = tmp_path / "bad.mcap"
    corrupted = bytearray(data)
    pos = chunk_offsets[1] + 200
    corrupted[pos:pos + 64] = bytes(64)
    bad.write_bytes(bytes(corrupted))
    rc, out, _ = _run_cli(["info", str(bad), "--verify"], capsys)
    assert rc == 1 and "1 corrupt chunks" in out
    rc, out, _ = _run_cli(["recover", str(bad), str(tmp_path / "rebuilt.mcap")], capsys)
    assert rc == 0 and "1 corrupt chunks skipped" in out
    rc, _, err = _run_cli(["recover", str(bad), str(tmp_path / "rebuilt.mcap")], capsys)
    assert rc == 2 and "already exists" in err


# --- slow disk ---------------------------------------------------------------------------------------


def test_a_slow_disk_drops_and_counts_instead_of_blocking_zenoh(tmp_path, capsys):
    out = tmp_path / "slow.mcap"
    port = find_free_tcp_port()
    rig = SyntheticRig(1)
    recorder = Recorder(RecorderConfig(out=out, rig=RIG, queue_size=8, raw_only=True))
    write = recorder.sink.write

    def slow_write(*args, **kwargs):  # a disk that needs 10 ms per message
        time.sleep(0.01)
        return write(*args, **kwargs)

    recorder.sink.write = slow_write
    key = keys.cam_features(RIG, "cam0")
    n = 200
    with open_session(loopback_config(listen_port=port)) as rec_session, \
            open_session(loopback_config(connect_ports=[port])) as pub_session:
        recorder.start(rec_session)
        # BLOCK, not the live DROP: Zenoh itself must lose nothing here, and a recorder callback that
        # blocked on the full queue would now stall this publisher (publish_s below).
        block = QoS(zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA_HIGH)
        pub = declare_publisher(pub_session, key, block)
        assert pub.wait_matching(10)
        msgs = [rig.features(rig.cams[0], rig.pose_at(0), i, time.time_ns()).encode() for i in range(n)]
        t0 = time.monotonic()
        for payload in msgs:
            pub.put_payload(payload)
        publish_s = time.monotonic() - t0
        deadline = time.monotonic() + 10
        while recorder.received < n and time.monotonic() < deadline:
            time.sleep(0.01)
        stats = recorder.stop()
    assert publish_s < 1.0  # the publisher never waited for the 2 s the disk would need
    assert stats["received"] == n
    assert stats["dropped"] > 0 and stats["dropped_by_topic"] == {key: stats["dropped"]}
    assert stats["recorded"] + stats["dropped"] == n  # nothing lost silently
    rc, info_out, _ = _run_cli(["info", str(out), "--json"], capsys)
    stored = json.loads(info_out)["recorder_stats"]
    assert rc == 0 and stored["dropped"] == stats["dropped"]
    assert stored["dropped_by_topic"] == {key: stats["dropped"]}
    assert json.loads(info_out)["channels"][-1]["count"] == stats["recorded"]


# --- units ------------------------------------------------------------------------------------------


def test_a_timed_flush_writes_the_open_chunk_to_disk(tmp_path):
    path = tmp_path / "flush.mcap"
    sink = McapSink(path, chunk_size=100 << 20, flush_interval_s=0.5)
    cid = sink.json_channel("/recorder/stats", "handtrack.RecorderStats")
    sink.write(cid, b"{}", 1)
    before = path.stat().st_size
    sink.flush()
    with open(path, "rb") as f:  # what a crash would leave: complete records up to the chunk
        data = f.read()
    assert len(data) > before
    from io import BytesIO

    from mcap.exceptions import EndOfFile
    from mcap.records import Message

    found = []
    try:
        for record in StreamReader(BytesIO(data)).records:
            if isinstance(record, Message):
                found.append(record.data)
    except EndOfFile:
        pass
    assert found == [b"{}"]
    sink.close()


def test_the_projected_model_matches_the_camera_model():
    rig = SyntheticRig(2)
    view = FoxgloveView(rig.hand)
    t = 1_000_000_000
    for cam in rig.cams:
        view.on_message(rig.info(cam, t), t)
    pose = rig.pose_at(0.3)
    view.on_message(rig.reference(pose, t), t)
    view.on_message(rig.fused(pose, 0, t), t)
    cam = rig.cams[1]
    state = view.references[-1]
    px = view.project(state, cam.cam_id)
    assert px == pytest.approx(cam.project_world(state.skeleton_points()) + FOXGLOVE_PIXEL_OFFSET)
    out = view.on_message(rig.features(cam, pose, 0, t), t)  # diagnostics now, annotations held
    assert [o.topic for o in out] == ["/cam1/diagnostics"]
    ann = view.flush()[0].message
    ref_lines = [p for p in ann.points if p.type == p.LINE_LIST][0]
    first_bone = np.array([[ref_lines.points[0].x, ref_lines.points[0].y],
                           [ref_lines.points[1].x, ref_lines.points[1].y]])
    assert first_bone == pytest.approx(px[[0, 1]])  # root -> thumb base


def test_every_json_schema_is_a_valid_schema():
    for name, schema in SCHEMAS.items():
        jsonschema.Draft202012Validator.check_schema(schema)
        assert schema["title"] == name


@pytest.mark.parametrize("sub", [[], ["replay"], ["info"], ["recover"]])
def test_every_command_explains_its_options(sub, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main([*sub, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "usage: recorder" in text and "exit codes" in text
    if not sub:
        assert "--out" in text and "--zenoh-config" in text and "recorder replay" in text
    if sub == ["replay"]:
        assert "--rate" in text and "--include-fusion" in text and "--connect" in text


def test_usage_errors_exit_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--flush-interval-s", "5", "--out", str(tmp_path / "x.mcap")])
    assert exc.value.code == 2
    existing = tmp_path / "exists.mcap"
    existing.write_bytes(b"")
    rc, _, err = _run_cli(["--out", str(existing), "--no-multicast-scouting"], capsys)
    assert rc == 2 and "already exists" in err


def test_the_foxglove_layout_shows_topics_and_fields_the_recorder_writes(recording):
    layout = json.loads((ROOT / "deploy" / "foxglove" / "handtrack-layout.json").read_text())
    with open(recording["path"], "rb") as f:
        summary = make_reader(f).get_summary()
    written = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
    panels = layout["configById"]
    for cam in ("cam0", "cam1"):
        mode = panels[f"Image!{cam}"]["imageMode"]
        assert written[mode["imageTopic"]].name == "foxglove.CompressedImage"
        assert written[mode["calibrationTopic"]].name == "foxglove.CameraCalibration"
        assert [written[t].name for t in mode["annotations"]] == ["foxglove.ImageAnnotations"]
    # gesture-service's topics are not in this recording: tests/test_gesture.py checks them
    assert {written[t].name for t in panels["3D!hand"]["topics"] if not t.startswith("/gesture/")} == {
        "foxglove.SceneUpdate", "foxglove.FrameTransforms"}
    plotted = [p["value"] for k, v in panels.items() if k.startswith("Plot!") for p in v["paths"]
               if not p["value"].startswith("/gesture/")]
    assert any(".joints_rad." in p for p in plotted) and any(p.startswith("/hand/errors.") for p in plotted)
    for path in plotted:  # every plotted field exists in its topic's JSON schema
        topic, *fields = path.split(".")
        if topic.startswith("/live/"):  # handtrack-live's own counters: tests/test_live.py
            continue
        node = json.loads(written[topic].data)
        for name in fields:
            node = node["properties"][name]
        assert "number" in node["type"] or node["type"] == "integer", path
    assert written[panels["RawMessages!status"]["topicPath"]].name == "handtrack.FusionStatus"
    # every panel in the tree is configured, and every configured panel is placed
    assert layout_panels_placed(layout) == set(panels)
