"""Keys and the Zenoh transport, with real sessions on explicit 127.0.0.1 endpoints.

Every session is opened with `with`, multicast scouting is off, and every wait has a
timeout, so a broken transport fails a test instead of hanging it.
"""

from __future__ import annotations

import argparse
import logging
import queue
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import zenoh

from common import keys
from common import messages as M
from common import transport as T
from common.config import ConfigError

WAIT_S = 3.0  # generous for a loaded CI machine; a healthy loopback link needs ~10 ms
T0_NS = 1_700_000_000_000_000_000


def wait_until(predicate: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.002)
    return True


def features(cam_id: str = "cam0", seq: int = 1) -> M.FeaturesMsg:
    corners = np.array([[300.0, 200.0], [340.0, 200.0], [340.0, 240.0], [300.0, 240.0]])
    tip = M.FingertipObs(np.array([360.0, 150.0]), 30.0, np.eye(5)[1], 1)
    return M.FeaturesMsg(cam_id, seq, T0_NS + seq, T0_NS + seq + 1000, 640, 480, (M.MarkerObs(0, corners),),
                         (tip,), None, b"", b"", True, {"project": 0.1})


def frame(cam_id: str = "cam0", seq: int = 1) -> M.FrameMsg:
    # A minimal byte string with the JPEG signature; the codec does not decode images.
    return M.FrameMsg(cam_id, seq, T0_NS + seq, T0_NS + seq, 64, 48, "jpeg", b"\xff\xd8\xff" + bytes(2000))


@pytest.fixture
def pair() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """(publisher side listening on a free port, subscriber side connecting to it)."""
    port = T.find_free_tcp_port()
    with T.open_session(T.loopback_config(listen_port=port)) as a, \
            T.open_session(T.loopback_config(connect_ports=[port])) as b:
        assert T.wait_for_peers(a, timeout_s=WAIT_S) and T.wait_for_peers(b, timeout_s=WAIT_S)
        yield a, b


# --- keys ------------------------------------------------------------------------------------------


def test_key_builders() -> None:
    assert keys.cam_frame("lab", "cam0") == "handtrack/lab/cam/cam0/frame"
    assert keys.cam_features("lab", "cam0") == "handtrack/lab/cam/cam0/features"
    assert keys.cam_info("lab", "cam-1.b") == "handtrack/lab/cam/cam-1.b/info"
    assert keys.alive_cam("lab", "cam0") == "handtrack/lab/alive/cam/cam0"
    assert keys.alive_cams("lab") == "handtrack/lab/alive/cam/*"
    assert keys.reference_pose("lab") == "handtrack/lab/reference/pose"
    assert keys.fusion_pose("default") == "handtrack/default/fusion/pose"
    assert keys.fusion_status("default") == "handtrack/default/fusion/status"
    assert keys.rig_all("lab") == "handtrack/lab/**"
    assert keys.cams_all("lab", "features") == "handtrack/lab/cam/*/features"
    for built in (keys.cams_all("lab", "frame"), keys.rig_all("lab"), keys.alive_cams("lab")):
        zenoh.KeyExpr(built)  # canonical, valid key expressions
    assert zenoh.KeyExpr(keys.cams_all("lab", "frame")).intersects(keys.cam_frame("lab", "cam3"))
    assert not zenoh.KeyExpr(keys.rig_all("lab")).intersects(keys.cam_frame("lab2", "cam3"))


def test_parse_key_recognises_every_kind() -> None:
    K = keys.KeyKind
    cases = {
        keys.cam_frame("r", "c0"): ("r", K.FRAME, "c0"),
        keys.cam_features("r", "c0"): ("r", K.FEATURES, "c0"),
        keys.cam_info("r", "c0"): ("r", K.INFO, "c0"),
        keys.alive_cam("r", "c0"): ("r", K.ALIVE_CAM, "c0"),
        keys.reference_pose("r"): ("r", K.REFERENCE_POSE, None),
        keys.fusion_pose("r"): ("r", K.FUSION_POSE, None),
        keys.fusion_status("r"): ("r", K.FUSION_STATUS, None),
    }
    for key, expected in cases.items():
        assert keys.parse_key(key)[:3] == expected and keys.parse_key(key).hand_id is None
        assert keys.parse_key(key).kind == expected[1]


@pytest.mark.parametrize("key", [
    "handtrack/r/cam/*/frame", "handtrack/r/**", "handtrack/r/cam/c0/depth", "other/r/fusion/pose",
    "handtrack/r/fusion/pose/left/extra", "handtrack/r/fusion/status/left", "handtrack/r/alive/cam/c/0",
    "handtrack//fusion/pose", "handtrack/r",
    "handtrack/r$/fusion/pose",
])
def test_parse_key_rejects_other_keys(key: str) -> None:
    with pytest.raises(ValueError):
        keys.parse_key(key)


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "a*", "$x", "a#b", "a?b", "a b", ".", "..", "x" * 65,
                                 3])
def test_bad_ids_are_rejected(bad: object) -> None:
    with pytest.raises(ValueError):
        keys.cam_frame("rig", bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        keys.fusion_pose(bad)  # type: ignore[arg-type]


# --- publish / subscribe -----------------------------------------------------------------------------


def test_features_and_frame_pub_sub(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    counter = T.DropCounter()
    log = logging.getLogger("test")
    got: queue.Queue[tuple[str, M.Message]] = queue.Queue()
    fkey, rkey = keys.cam_features("t", "cam0"), keys.cam_frame("t", "cam0")

    def on_message(key: str, msg: M.Message) -> None:
        got.put((key, msg))

    with T.subscribe_messages(b, keys.cams_all("t", "features"), on_message, counter, log), \
            T.subscribe_ring(b, rkey, capacity=4) as ring, \
            T.declare_publisher(a, fkey) as fpub, T.declare_frame_publisher(a, rkey) as rpub:
        assert fpub.wait_matching(WAIT_S) and rpub.wait_matching(WAIT_S)
        fpub.put(features())
        rpub.put(frame())
        key, msg = got.get(timeout=WAIT_S)
        assert key == fkey and msg == features()
        sample = T.recv_timeout(ring, WAIT_S)
        assert sample is not None
        assert T.decode_sample(sample, "frame", counter, log) == frame()
        assert T.sample_key(sample) == rkey
        assert sample.congestion_control == zenoh.CongestionControl.DROP
        assert sample.priority == zenoh.Priority.DATA_LOW
        assert str(sample.encoding) == T.MSGPACK_ENCODING
        assert counter.total == 0 and fpub.sent == 1 and rpub.sent == 1


def test_publisher_checks_message_type_and_key(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, _ = pair
    with T.declare_publisher(a, keys.cam_features("t", "cam0")) as pub:
        with pytest.raises(TypeError):
            pub.put(frame())  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        T.declare_frame_publisher(a, keys.cam_features("t", "cam0"))
    with pytest.raises(ValueError):
        T.declare_publisher(a, keys.alive_cam("t", "cam0"))
    with pytest.raises(ValueError):
        T.declare_publisher(a, keys.cams_all("t", "frame"))  # wildcards cannot be published on


def test_qos_table_covers_every_message_kind() -> None:
    assert set(T.QOS_BY_KIND) == set(T.MSG_TYPE_BY_KIND)
    assert all(q.congestion_control == zenoh.CongestionControl.DROP for q in T.QOS_BY_KIND.values())
    assert T.QOS_BY_KIND[keys.KeyKind.FRAME].priority == zenoh.Priority.DATA_LOW
    assert T.QOS_BY_KIND[keys.KeyKind.FEATURES].priority == zenoh.Priority.DATA_HIGH


def test_ring_subscriber_keeps_only_the_latest(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    key = keys.cam_frame("t", "cam0")
    counter, log = T.DropCounter(), logging.getLogger("test")
    n = 200
    witness = b.declare_subscriber(key, zenoh.handlers.FifoChannel(n + 10))  # sees every sample
    with witness, T.subscribe_ring(b, key, capacity=2) as ring, T.declare_frame_publisher(a, key) as pub:
        assert pub.wait_matching(WAIT_S)
        for seq in range(n):
            pub.put(frame(seq=seq))
        seen: list[int] = []

        def witness_saw_last() -> bool:
            seen.extend(T.decode_sample(s, "frame", counter, log).seq for s in T.drain(witness))
            return bool(seen) and seen[-1] == n - 1

        assert wait_until(witness_saw_last)
        assert seen == list(range(n))  # nothing was lost on the way: the ring alone discarded
        time.sleep(0.05)  # the ring is filled by the same delivery, just after the witness
        latest = [T.decode_sample(s, "frame", counter, log).seq for s in T.drain(ring)]
        assert latest == [n - 2, n - 1]
        assert T.drain(ring) == [] and T.recv_timeout(ring, 0.01) is None


def test_liveliness_token_appears_and_disappears_with_its_session() -> None:
    port = T.find_free_tcp_port()
    key = keys.alive_cam("t", "cam7")
    events: queue.Queue[tuple[str, bool]] = queue.Queue()
    with T.open_session(T.loopback_config(listen_port=port)) as watcher, \
            T.subscribe_alive(watcher, keys.alive_cams("t"), lambda k, alive: events.put((k, alive))), \
            T.AliveSet(watcher, keys.alive_cams("t")) as alive_set:
        with T.open_session(T.loopback_config(connect_ports=[port])) as camera:
            assert T.wait_for_peers(camera, timeout_s=WAIT_S)
            token = T.declare_alive_token(camera, key)
            assert events.get(timeout=WAIT_S) == (key, True)
            assert wait_until(lambda: alive_set.cam_ids() == {"cam7"})
            assert T.query_alive(watcher, keys.alive_cams("t"), timeout_s=WAIT_S) == {key}
            assert token is not None  # kept declared: the session closing must end it
        assert events.get(timeout=WAIT_S) == (key, False)
        assert wait_until(lambda: alive_set.cam_ids() == frozenset())
        assert T.query_alive(watcher, keys.alive_cams("t"), timeout_s=0.5) == set()


def test_alive_token_rejects_other_keys(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    with pytest.raises(ValueError):
        T.declare_alive_token(pair[0], keys.cam_frame("t", "cam0"))


# --- drops -----------------------------------------------------------------------------------------


def test_decode_sample_counts_garbage_and_never_raises(pair: tuple[zenoh.Session, zenoh.Session],
                                                       caplog: pytest.LogCaptureFixture) -> None:
    a, b = pair
    key = keys.cam_features("t", "cam0")
    counter, log = T.DropCounter(), logging.getLogger("test.drops")
    with T.subscribe_ring(b, key, capacity=16) as ring, T.declare_publisher(a, key) as pub:
        assert pub.wait_matching(WAIT_S)
        pub.put_payload(b"\x00garbage, not msgpack")
        pub.put_payload(b"\xc1")
        pub.put_payload(frame().encode())  # a frame on a features key
        pub.put(features(cam_id="cam1"))  # another camera's message on cam0's key
        pub.put(features(cam_id="cam0", seq=5))  # the one valid message
        samples: list[zenoh.Sample] = []

        def got_all() -> bool:
            samples.extend(T.drain(ring))
            return len(samples) >= 5

        assert wait_until(got_all)
        with caplog.at_level(logging.WARNING, logger="test.drops"):
            results = [T.decode_sample(s, None, counter, log) for s in samples]
    assert results[:4] == [None] * 4
    assert isinstance(results[4], M.FeaturesMsg) and results[4].seq == 5
    assert counter.counts() == {"not_msgpack": 2, "wrong_type": 1, "key_mismatch": 1}
    assert counter["not_msgpack"] == 2 and counter["bad_field"] == 0 and counter.total == 4
    # Rate-limited: the second not_msgpack drop within the interval is counted, not logged.
    assert len([r for r in caplog.records if "not_msgpack" in r.getMessage()]) == 1
    assert len(caplog.records) == 3


def test_drop_counter_rate_limits_logs() -> None:
    now = [100.0]
    counter = T.DropCounter(log_interval_s=5.0, clock=lambda: now[0])
    assert counter.log_due("bad_field") == 0
    assert counter.log_due("bad_field") is None
    assert counter.log_due("too_large") == 0  # limits are per reason
    now[0] += 2.0
    assert counter.log_due("bad_field") is None
    now[0] += 3.5
    assert counter.log_due("bad_field") == 2  # two drops went unlogged since the last line
    assert counter.add("bad_field") == 1 and counter.add("bad_field", 3) == 4


# --- CLI and config --------------------------------------------------------------------------------


def parser() -> argparse.ArgumentParser:
    return T.add_zenoh_args(argparse.ArgumentParser(prog="test"))


def test_cli_args_build_configs_whose_endpoints_are_used() -> None:
    port = T.find_free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    listen_args = parser().parse_args(["--listen", endpoint, "--no-multicast-scouting", "--rig-name", "lab1"])
    connect_args = parser().parse_args(["--connect", endpoint, "--listen", "tcp/127.0.0.1:0",
                                        "--zenoh-mode", "peer", "--no-multicast-scouting"])
    assert listen_args.rig_name == "lab1" and connect_args.rig_name == T.DEFAULT_RIG_NAME
    listen_cfg = T.zenoh_config_from_args(listen_args, environ={})
    connect_cfg = T.zenoh_config_from_args(connect_args, environ={})
    assert T.config_value(listen_cfg, "listen/endpoints") == [endpoint]
    assert T.config_value(connect_cfg, "connect/endpoints") == [endpoint]
    assert T.config_value(connect_cfg, "mode") == "peer"
    assert T.config_value(connect_cfg, "scouting/multicast/enabled") is False
    key = keys.fusion_pose(listen_args.rig_name)
    pose = M.PoseMsg.from_pose_vector(np.zeros(26), t_capture_ns=T0_NS, t_publish_ns=T0_NS, mode="single",
                                      frame_id="cam0", seq=0, status="lost")
    with T.open_session(listen_cfg) as a, T.open_session(connect_cfg) as b:
        assert T.wait_for_peers(b, timeout_s=WAIT_S)
        with T.subscribe_ring(b, key, 1) as ring, T.declare_publisher(a, key) as pub:
            assert pub.wait_matching(WAIT_S)
            pub.put(pose)
            sample = T.recv_timeout(ring, WAIT_S)
            assert sample is not None
            assert T.decode_sample(sample, None, T.DropCounter(), logging.getLogger()) == pose
            assert sample.express and sample.priority == zenoh.Priority.DATA_HIGH


def test_cli_defaults_leave_zenoh_defaults() -> None:
    cfg = T.zenoh_config_from_args(parser().parse_args([]), environ={})
    assert T.config_value(cfg, "connect/endpoints") == []
    assert T.config_value(cfg, "scouting/multicast/enabled") is None  # Zenoh's default: enabled


@pytest.mark.parametrize("argv", [
    ["--connect", "not-an-endpoint"], ["--listen", "tcp"], ["--zenoh-mode", "server"], ["--rig-name", "a/b"],
    ["--rig-name", "*"],
])
def test_cli_rejects_bad_values(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        parser().parse_args(argv)
    assert "error" in capsys.readouterr().err


def test_cli_help_documents_every_option(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        parser().parse_args(["--help"])
    out = capsys.readouterr().out
    for flag in ("--zenoh-config", "--connect", "--listen", "--zenoh-mode", "--no-multicast-scouting",
                 "--rig-name"):
        assert flag in out


def test_config_file_then_flags(tmp_path) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text('{\n  // JSON5: comments and trailing commas\n  mode: "client",\n'
                    '  connect: { endpoints: ["tcp/10.0.0.1:7447"], },\n}\n')
    args = parser().parse_args(["--zenoh-config", str(path), "--zenoh-mode", "peer"])
    cfg = T.zenoh_config_from_args(args, environ={})
    assert T.config_value(cfg, "mode") == "peer"  # the flag overrides the file
    assert T.config_value(cfg, "connect/endpoints") == ["tcp/10.0.0.1:7447"]  # the file's value stays
    from_env = T.zenoh_config_from_args(parser().parse_args([]), environ={T.ZENOH_CONFIG_ENV: str(path)})
    assert T.config_value(from_env, "mode") == "client"


def test_config_file_errors_name_the_file(tmp_path) -> None:
    bad = tmp_path / "broken.json5"
    bad.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:0"] }')  # unclosed brace
    with pytest.raises(ConfigError, match="broken.json5"):
        T.zenoh_config_from_args(parser().parse_args(["--zenoh-config", str(bad)]), environ={})
    wrong = tmp_path / "wrong.json5"
    wrong.write_text('{ mode: "pear" }')
    with pytest.raises(ConfigError, match=r"wrong\.json5.*pear"):
        T.load_zenoh_config_file(wrong)
    with pytest.raises(ConfigError, match="missing.json5"):
        T.load_zenoh_config_file(tmp_path / "missing.json5")


def test_open_session_reports_unusable_endpoint() -> None:
    port = T.find_free_tcp_port()
    with T.open_session(T.loopback_config(listen_port=port)):
        with pytest.raises(T.TransportError, match="Zenoh session"):
            with T.open_session(T.loopback_config(listen_port=port)):
                pass
