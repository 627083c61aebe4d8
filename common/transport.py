"""The Zenoh adapter: CLI options, sessions, publishers with their QoS, subscribers, liveliness.

The only module of handtrack that imports zenoh. Services call these helpers and hand
decoded dataclasses (common.messages) to their own logic; nothing here does math.

QoS per stream (docs/protocol.md, "QoS"). Every stream uses congestion control DROP:

- Zenoh's BLOCK makes `put()` wait while a link's transmit queue is full. In a peer
  network one slow subscriber (a recorder on Wi-Fi, a laptop in a debugger) would then
  stall the camera's capture loop, and through it fusion and every other consumer.
- Every handtrack stream is periodic and superseded by its next sample (info is re-sent
  every second), so losing a sample under congestion costs less than a stall.
  Consumers see the loss as a gap in `seq`.

Priorities order the streams that share a link: features and poses (small, latency
critical) before the bulk JPEG frames, so a saturated link drops frames first.

| kind            | congestion | priority   | express |
|-----------------|------------|------------|---------|
| frame           | DROP       | DATA_LOW   | no      |
| features        | DROP       | DATA_HIGH  | no      |
| info            | DROP       | DATA       | no      |
| reference_pose  | DROP       | DATA_HIGH  | no      |
| fusion_pose     | DROP       | DATA_HIGH  | yes     |
| fusion_status   | DROP       | DATA_LOW   | no      |
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import zenoh

from common import keys
from common.config import ConfigError
from common.keys import KeyKind
from common.messages import (
    DEFAULT_MAX_FUTURE_NS,
    MAX_PAYLOAD_BYTES,
    Message,
    MessageError,
    MsgType,
    Reason,
    decode,
)

DEFAULT_RIG_NAME = "default"
ZENOH_MODES: tuple[str, ...] = ("peer", "client", "router")
ZENOH_CONFIG_ENV = "ZENOH_CONFIG"  # Zenoh's own convention for a config file path
MSGPACK_ENCODING = "application/msgpack"
# Polling period of `recv_timeout`: zenoh handlers have no timed recv; 1 ms adds at most
# 1 ms latency at negligible CPU.
POLL_INTERVAL_S = 0.001
DEFAULT_LOG_INTERVAL_S = 5.0  # at most one drop log line per reason per 5 s

_ENDPOINT_RE = re.compile(r"[a-z0-9]+/\S+")
_RUST_LOCATION_RE = re.compile(r" at \S+\.rs:\d+\.?")


class TransportError(RuntimeError):
    """A Zenoh session could not be opened or configured."""


def _zerror_text(exc: BaseException) -> str:
    """Zenoh's error text without the Rust source locations."""
    return _RUST_LOCATION_RE.sub("", str(exc)).strip()


# --- QoS ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class QoS:
    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool = False


_DROP = zenoh.CongestionControl.DROP
QOS_BY_KIND: Mapping[KeyKind, QoS] = MappingProxyType({
    KeyKind.FRAME: QoS(_DROP, zenoh.Priority.DATA_LOW),
    KeyKind.FEATURES: QoS(_DROP, zenoh.Priority.DATA_HIGH),
    KeyKind.INFO: QoS(_DROP, zenoh.Priority.DATA),
    KeyKind.REFERENCE_POSE: QoS(_DROP, zenoh.Priority.DATA_HIGH),
    # express: sent at once instead of batched; a pose is small and latency is its point.
    KeyKind.FUSION_POSE: QoS(_DROP, zenoh.Priority.DATA_HIGH, express=True),
    KeyKind.FUSION_STATUS: QoS(_DROP, zenoh.Priority.DATA_LOW),
    # An event is rare and acted on (an application's command): express, high priority.
    KeyKind.GESTURE_EVENT: QoS(_DROP, zenoh.Priority.DATA_HIGH, express=True),
    KeyKind.GESTURE_STATE: QoS(_DROP, zenoh.Priority.DATA),
})

MSG_TYPE_BY_KIND: Mapping[KeyKind, MsgType] = MappingProxyType({
    KeyKind.FRAME: MsgType.FRAME,
    KeyKind.FEATURES: MsgType.FEATURES,
    KeyKind.INFO: MsgType.CAMERA_INFO,
    KeyKind.REFERENCE_POSE: MsgType.REFERENCE_POSE,
    KeyKind.FUSION_POSE: MsgType.POSE,
    KeyKind.FUSION_STATUS: MsgType.STATUS,
    KeyKind.GESTURE_EVENT: MsgType.GESTURE_EVENT,
    KeyKind.GESTURE_STATE: MsgType.GESTURE_STATE,
})


# --- CLI and config ----------------------------------------------------------------------------


def _endpoint_arg(value: str) -> str:
    if _ENDPOINT_RE.fullmatch(value) is None:
        raise argparse.ArgumentTypeError(
            f"expected a Zenoh endpoint <protocol>/<address>, e.g. tcp/192.168.1.10:7447, got {value!r}")
    return value


def _rig_name_arg(value: str) -> str:
    problem = keys.id_problem(value)
    if problem is not None:
        raise argparse.ArgumentTypeError(problem)
    return value


def add_zenoh_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the Zenoh options every handtrack CLI shares (and `--rig-name`); returns `parser`."""
    g = parser.add_argument_group(
        "Zenoh transport",
        "Without options: peer mode with Zenoh's multicast scouting, which finds the other "
        "processes on this machine and on the LAN. Across networks, run a Zenoh router and "
        "use --zenoh-mode client --connect tcp/<router>:7447.",
    )
    g.add_argument("--zenoh-config", metavar="FILE", type=Path, default=None,
                   help=f"Zenoh JSON5 config file (TLS, auth, access control, ...); default: "
                        f"${ZENOH_CONFIG_ENV} if set. The options below override it.")
    g.add_argument("--connect", metavar="ENDPOINT", action="append", type=_endpoint_arg, default=None,
                   help="endpoint to connect to, e.g. tcp/192.168.1.10:7447; repeatable; replaces "
                        "connect/endpoints of the config file")
    g.add_argument("--listen", metavar="ENDPOINT", action="append", type=_endpoint_arg, default=None,
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447; repeatable; replaces "
                        "listen/endpoints of the config file")
    g.add_argument("--zenoh-mode", choices=ZENOH_MODES, default=None,
                   help="Zenoh session mode (default: the config file's, else peer)")
    g.add_argument("--no-multicast-scouting", action="store_true",
                   help="do not discover peers by UDP multicast; only --connect endpoints are used")
    g.add_argument("--rig-name", metavar="NAME", type=_rig_name_arg, default=DEFAULT_RIG_NAME,
                   help="rig name, the <rig> of every key handtrack/<rig>/...; several rigs can share "
                        f"one Zenoh network (default: {DEFAULT_RIG_NAME})")
    return parser


def load_zenoh_config_file(path: str | Path) -> zenoh.Config:
    """Parse a Zenoh JSON5 (or YAML) config file; every failure is a ConfigError naming it."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(path, "", "an existing Zenoh JSON5 config file")
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ConfigError(path, "", f"a valid Zenoh JSON5 config ({_zerror_text(exc)})") from None


def _insert(config: zenoh.Config, key: str, value: Any, flag: str) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ConfigError(flag, "", f"a valid value for Zenoh's {key} ({_zerror_text(exc)})", value) from None


def zenoh_config_from_args(args: argparse.Namespace,
                           environ: Mapping[str, str] | None = None) -> zenoh.Config:
    """Zenoh config: the file (--zenoh-config, else $ZENOH_CONFIG), then the flags on top.

    Raises ConfigError for a missing or malformed file or an invalid flag value.
    """
    env = os.environ if environ is None else environ
    path = getattr(args, "zenoh_config", None) or env.get(ZENOH_CONFIG_ENV) or None
    config = load_zenoh_config_file(path) if path else zenoh.Config()
    if getattr(args, "zenoh_mode", None):
        _insert(config, "mode", args.zenoh_mode, "--zenoh-mode")
    if getattr(args, "connect", None):
        _insert(config, "connect/endpoints", list(args.connect), "--connect")
    if getattr(args, "listen", None):
        _insert(config, "listen/endpoints", list(args.listen), "--listen")
    if getattr(args, "no_multicast_scouting", False):
        _insert(config, "scouting/multicast/enabled", False, "--no-multicast-scouting")
    return config


def config_value(config: zenoh.Config, key: str) -> Any:
    """The value at `key` (e.g. "connect/endpoints") of a Zenoh config, as Python data."""
    return json.loads(config.get_json(key))


def loopback_config(listen_port: int | None = None, connect_ports: Sequence[int] = ()) -> zenoh.Config:
    """Deterministic test config: peer mode, explicit tcp/127.0.0.1 endpoints, no multicast.

    Without `listen_port` the session does not listen at all (it only connects).
    """
    config = zenoh.Config()
    listen = [] if listen_port is None else [f"tcp/127.0.0.1:{int(listen_port)}"]
    _insert(config, "mode", "peer", "loopback_config")
    _insert(config, "listen/endpoints", listen, "loopback_config")
    connect = [f"tcp/127.0.0.1:{int(p)}" for p in connect_ports]
    _insert(config, "connect/endpoints", connect, "loopback_config")
    _insert(config, "scouting/multicast/enabled", False, "loopback_config")
    return config


def find_free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# --- sessions --------------------------------------------------------------------------------------


@contextmanager
def open_session(config: zenoh.Config) -> Iterator[zenoh.Session]:
    """Open a Zenoh session and close it on exit (an unclosed session with callbacks hangs exit)."""
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        raise TransportError(f"cannot open the Zenoh session: {_zerror_text(exc)}") from None
    with session:
        yield session


def wait_for_peers(session: zenoh.Session, n: int = 1, timeout_s: float = 2.0) -> bool:
    """Wait until the session is connected to at least `n` peers or routers; False on timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        info = session.info
        if len(info.peers_zid()) + len(info.routers_zid()) >= n:
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(POLL_INTERVAL_S)


# --- publishers ------------------------------------------------------------------------------------


class MessagePublisher:
    """A Zenoh publisher for one handtrack key, with that key's QoS and message type."""

    def __init__(self, publisher: zenoh.Publisher, key: str, msg_type: MsgType):
        self._pub = publisher
        self.key = key
        self.msg_type = msg_type
        self.sent = 0

    def put(self, msg: Message) -> None:
        """Encode and publish `msg`; TypeError if it is not this key's message type."""
        if msg.TYPE is not self.msg_type:
            raise TypeError(f"{self.key}: expected a {self.msg_type.value} message, got {msg.TYPE.value}")
        self.put_payload(msg.encode())

    def put_payload(self, payload: bytes) -> None:
        """Publish already-encoded bytes (recorder replay re-publishes exactly what it recorded)."""
        self._pub.put(payload)
        self.sent += 1

    @property
    def matching(self) -> bool:
        """True when at least one subscriber matches this key."""
        return bool(self._pub.matching_status.matching)

    def wait_matching(self, timeout_s: float) -> bool:
        """Wait until a subscriber matches; False on timeout."""
        deadline = time.monotonic() + timeout_s
        while not self.matching:
            if time.monotonic() >= deadline:
                return False
            time.sleep(POLL_INTERVAL_S)
        return True

    def close(self) -> None:
        self._pub.undeclare()

    def __enter__(self) -> MessagePublisher:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def declare_publisher(session: zenoh.Session, key: str, qos: QoS | None = None) -> MessagePublisher:
    """Publisher for a concrete handtrack key; QoS from QOS_BY_KIND unless given."""
    parsed = keys.parse_key(key)
    if parsed.kind not in MSG_TYPE_BY_KIND:
        raise ValueError(f"{key}: {parsed.kind.value} keys carry no messages (use declare_alive_token)")
    q = QOS_BY_KIND[parsed.kind] if qos is None else qos
    pub = session.declare_publisher(
        key,
        encoding=zenoh.Encoding(MSGPACK_ENCODING),
        congestion_control=q.congestion_control,
        priority=q.priority,
        express=q.express,
    )
    return MessagePublisher(pub, key, MSG_TYPE_BY_KIND[parsed.kind])


def declare_frame_publisher(session: zenoh.Session, key: str) -> MessagePublisher:
    """Frame publisher: congestion control DROP, priority DATA_LOW (frames yield to features)."""
    if keys.parse_key(key).kind is not KeyKind.FRAME:
        raise ValueError(f"{key}: expected a .../cam/<cam_id>/frame key")
    return declare_publisher(session, key)


# --- subscribers -----------------------------------------------------------------------------------


def subscribe_ring(session: zenoh.Session, key: str, capacity: int) -> zenoh.Subscriber:
    """Subscriber whose queue keeps only the latest `capacity` samples (older ones are dropped).

    Read with `recv_timeout` or `drain`; a slow reader never slows the publisher.
    """
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"capacity: expected an integer >= 1, got {capacity!r}")
    return session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))


def subscribe_callback(session: zenoh.Session, key: str,
                       on_sample: Callable[[zenoh.Sample], Any]) -> zenoh.Subscriber:
    """Subscriber calling `on_sample` on a Zenoh thread: decode and enqueue there, nothing more."""
    return session.declare_subscriber(key, on_sample)


def subscribe_messages(
    session: zenoh.Session,
    key: str,
    on_message: Callable[[str, Message], Any],
    counter: DropCounter,
    log: logging.Logger,
    expected_type: MsgType | str | None = None,
    max_future_ns: int | None = DEFAULT_MAX_FUTURE_NS,
    admit: Callable[[keys.ParsedKey], str | None] | None = None,
) -> zenoh.Subscriber:
    """Subscriber calling `on_message(key, msg)` for every valid message; bad ones are counted.

    `admit(parsed_key)`: before the payload is read, a drop reason to count, "" to refuse the
    sample uncounted here (the consumer counts it), or None to go on.
    """

    def _on_sample(sample: zenoh.Sample) -> None:
        msg = decode_sample(sample, expected_type, counter, log, max_future_ns=max_future_ns, admit=admit)
        if msg is not None:
            on_message(str(sample.key_expr), msg)

    return session.declare_subscriber(key, _on_sample)


def recv_timeout(subscriber: zenoh.Subscriber, timeout_s: float) -> zenoh.Sample | None:
    """Next sample of a channel subscriber, or None after `timeout_s` (polls every 1 ms)."""
    deadline = time.monotonic() + timeout_s
    while True:
        sample = subscriber.try_recv()
        if sample is not None:
            return sample
        if time.monotonic() >= deadline:
            return None
        time.sleep(POLL_INTERVAL_S)


def drain(subscriber: zenoh.Subscriber, max_items: int | None = None) -> list[zenoh.Sample]:
    """Every sample queued now (at most `max_items`), oldest first, without waiting."""
    out: list[zenoh.Sample] = []
    while max_items is None or len(out) < max_items:
        sample = subscriber.try_recv()
        if sample is None:
            break
        out.append(sample)
    return out


def sample_key(sample: zenoh.Sample) -> str:
    return str(sample.key_expr)


def sample_payload(sample: zenoh.Sample) -> bytes:
    return sample.payload.to_bytes()


# --- liveliness ------------------------------------------------------------------------------------


def declare_alive_token(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Liveliness token (a context manager): alive while declared and the session is up."""
    if keys.parse_key(key).kind is not KeyKind.ALIVE_CAM:
        raise ValueError(f"{key}: expected a handtrack/<rig>/alive/cam/<cam_id> key")
    return session.liveliness().declare_token(key)


def subscribe_alive(session: zenoh.Session, key_expr: str, on_change: Callable[[str, bool], Any],
                    history: bool = True) -> zenoh.Subscriber:
    """Call `on_change(key, alive)` when a token appears (True) or disappears (False).

    With `history`, tokens that already exist are reported at once.
    """

    def _on_sample(sample: zenoh.Sample) -> None:
        on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    return session.liveliness().declare_subscriber(key_expr, _on_sample, history=history)


def query_alive(session: zenoh.Session, key_expr: str, timeout_s: float = 1.0) -> set[str]:
    """Keys of the liveliness tokens alive now that match `key_expr`."""
    alive: set[str] = set()
    for reply in session.liveliness().get(key_expr, timeout=timeout_s):
        if reply.ok is not None:
            alive.add(str(reply.ok.key_expr))
    return alive


class AliveSet:
    """Thread-safe set of live tokens under `key_expr`, kept up to date by a liveliness subscriber."""

    def __init__(self, session: zenoh.Session, key_expr: str):
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._sub = subscribe_alive(session, key_expr, self._on_change, history=True)

    def _on_change(self, key: str, alive: bool) -> None:
        with self._lock:
            if alive:
                self._alive.add(key)
            else:
                self._alive.discard(key)

    @property
    def alive_keys(self) -> frozenset[str]:
        with self._lock:
            return frozenset(self._alive)

    def cam_ids(self) -> frozenset[str]:
        """Camera ids of the live `alive/cam/<cam_id>` tokens."""
        out = set()
        for key in self.alive_keys:
            try:
                parsed = keys.parse_key(key)
            except ValueError:
                continue
            if parsed.cam_id is not None:
                out.add(parsed.cam_id)
        return frozenset(out)

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> AliveSet:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


# --- drops -----------------------------------------------------------------------------------------


class DropCounter:
    """Thread-safe counts of dropped samples by reason, with per-reason log rate limiting."""

    def __init__(self, log_interval_s: float = DEFAULT_LOG_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic):
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._last_log: dict[str, float] = {}
        self._unlogged: Counter[str] = Counter()
        self._interval_s = log_interval_s
        self._clock = clock

    def add(self, reason: str, n: int = 1) -> int:
        """Count `n` drops of `reason`; returns the new total for that reason."""
        key = str(reason)
        with self._lock:
            self._counts[key] += n
            return self._counts[key]

    def __getitem__(self, reason: str) -> int:
        with self._lock:
            return self._counts[str(reason)]

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def log_due(self, reason: str) -> int | None:
        """None if a log line for `reason` was written within the interval (the drop is
        remembered); else the number of drops not logged since the last line."""
        key = str(reason)
        now = self._clock()
        with self._lock:
            last = self._last_log.get(key)
            if last is not None and now - last < self._interval_s:
                self._unlogged[key] += 1
                return None
            self._last_log[key] = now
            return self._unlogged.pop(key, 0)


def decode_sample(
    sample: zenoh.Sample,
    expected_type: MsgType | str | None,
    counter: DropCounter,
    log: logging.Logger,
    *,
    max_future_ns: int | None = DEFAULT_MAX_FUTURE_NS,
    now_ns: int | None = None,
    admit: Callable[[keys.ParsedKey], str | None] | None = None,
) -> Message | None:
    """The sample's message, or None (counted in `counter` and logged, rate-limited). Never raises.

    Checks, cheapest first (docs/protocol.md, drop reasons): the key must be a handtrack
    stream key with valid id chunks (`unknown_key`); `expected_type` None takes the type
    from the key (`.../frame` -> frame, ...). Then the payload, with a per-camera message's
    `cam_id` against the key's (`key_mismatch`) and its stamps against this machine's wall
    clock, `now_ns` (default: now), plus `max_future_ns` (`bad_time`; None: no clock check)
    before any field is built. `admit(parsed_key)` may refuse the sample first (its reason
    is counted), e.g. a camera beyond the consumer's camera table. Delete samples are ignored.
    """
    if sample.kind != zenoh.SampleKind.PUT:
        return None
    key = str(sample.key_expr)
    try:
        parsed = keys.parse_stream_key(key)  # the one key check
    except ValueError as exc:
        _count_drop(counter, log, Reason.UNKNOWN_KEY, key, str(exc))
        return None
    refused = None if admit is None else admit(parsed)
    if refused:
        _count_drop(counter, log, refused, key, "refused by the consumer before decoding")
    if refused is not None:  # "" : refused, and the consumer counted it itself
        return None
    if expected_type is None:
        expected_type = MSG_TYPE_BY_KIND[parsed.kind]
    limit = MAX_PAYLOAD_BYTES[MsgType(expected_type)]
    if len(sample.payload) > limit:  # before copying the payload out of Zenoh
        _count_drop(counter, log, Reason.TOO_LARGE, key, f"{len(sample.payload)} bytes > {limit}")
        return None
    if max_future_ns is None:
        now_ns = None
    elif now_ns is None:
        now_ns = time.time_ns()
    try:
        return decode(sample.payload.to_bytes(), expected_type, key_cam_id=parsed.cam_id, now_ns=now_ns,
                      max_future_ns=max_future_ns or 0)
    except MessageError as exc:
        _count_drop(counter, log, exc.reason, key, exc.detail)
        return None


def _count_drop(counter: DropCounter, log: logging.Logger, reason: str, key: str, detail: str) -> None:
    total = counter.add(reason)
    unlogged = counter.log_due(reason)
    if unlogged is not None:
        more = f" (+{unlogged} more since the last report)" if unlogged else ""
        log.warning("dropped a sample on %s: %s: %s [%d %s drops in total]%s",
                    key, reason, detail, total, reason, more)
