"""`handtrack-live`: a live Foxglove WebSocket server with the recording's view of a rig.

Subscribes to handtrack/<rig>/** like the recorder and serves, through Foxglove's own SDK
(`foxglove-sdk`, protocol `foxglove.websocket.v1`), the same topics, schemas and log times
as the recorder's Foxglove view (services/recorder/view.py): images with annotations,
calibration, /tf, the 3-D skeleton, joint plots, diagnostics and fusion status, for every
hand of the rig (a further hand's topics end in /<hand_id>). The shipped layouts
(deploy/foxglove/handtrack-layout.json, handtrack-layout-two-hands.json) therefore open
both the connection and a recording.

Never stalls the pipeline: Zenoh callbacks only enqueue on a bounded queue (full: the
sample is dropped and counted); one worker thread decodes, builds the view and logs it to
the SDK, which keeps a bounded queue per viewer and drops that viewer's oldest messages
when it falls behind. Any number of viewers connect and disconnect at will. Counters go to
/live/stats once a second.
"""

from __future__ import annotations

import argparse
import logging
import queue
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import foxglove
import zenoh

from common import keys
from common.config import ConfigError
from common.hand_model import HandModel
from common.keys import KeyKind
from common.messages import MessageError, decode
from common.transport import (
    DEFAULT_RIG_NAME,
    MSG_TYPE_BY_KIND,
    DropCounter,
    TransportError,
    add_zenoh_args,
    open_session,
    zenoh_config_from_args,
)
from services.lifecycle import stop_on_signals
from services.recorder.view import HAND_HELP, FoxgloveView, HandModels, Output, encode, schema_of

log = logging.getLogger("live")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765  # Foxglove's default "Open connection" address: ws://localhost:8765
STATS_TOPIC = "/live/stats"
LOOPBACK_HOSTS = frozenset({"127.0.0.1", "localhost", "::1"})
_STOP = object()
_LOG_INTERVAL_S = 5.0

LIVE_STATS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "handtrack.LiveStats",
    "description": "Counters of handtrack-live, cumulative since start, about once a second.",
    "type": "object",
    "properties": {
        "t_ns": {"type": "integer", "minimum": 0, "description": "wall clock (ns since the Unix epoch)"},
        "received": {"type": "integer", "minimum": 0, "description": "samples received from Zenoh"},
        "dropped": {"type": "integer", "minimum": 0,
                    "description": "samples dropped because the conversion queue was full"},
        "invalid": {"type": "integer", "minimum": 0,
                    "description": "samples that are not handtrack messages"},
        "view_errors": {"type": "integer", "minimum": 0},
        "published": {"type": "integer", "minimum": 0, "description": "view messages logged to the server"},
        "queue_depth": {"type": "integer", "minimum": 0},
        "viewers": {"type": "integer", "minimum": 0, "description": "connected viewers with a subscription"},
    },
    "required": ["t_ns", "received", "dropped", "invalid", "view_errors", "published", "queue_depth",
                 "viewers"],
    "additionalProperties": False,
}


@dataclass
class LiveConfig:
    rig: str = DEFAULT_RIG_NAME
    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT  # 0: any free port (see LiveServer.port)
    queue_size: int = 256  # messages (~2 s of two cameras); beyond, samples are dropped and counted
    backlog: int = 256  # per-viewer SDK queue in messages; a slow viewer loses its oldest beyond it
    annotation_hold_s: float = 0.5
    match_tolerance_s: float = 0.001
    static_period_s: float = 1.0  # calibration and camera /tf again, for viewers that join later
    stats_period_s: float = 1.0


class _Listener:
    """Counts the viewers' subscriptions (SDK callbacks: only bookkeeping here)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: dict[int, set[int]] = {}

    def on_subscribe(self, client, channel) -> None:
        with self._lock:
            self._subs.setdefault(client.id, set()).add(channel.id)

    def on_unsubscribe(self, client, channel) -> None:
        with self._lock:
            chans = self._subs.get(client.id)
            if chans is not None:
                chans.discard(channel.id)
                if not chans:
                    del self._subs[client.id]

    @property
    def viewers(self) -> int:
        with self._lock:
            return len(self._subs)


class LiveServer:
    """The Foxglove WebSocket server of one rig. `start(session)`, later `stop()`."""

    def __init__(self, config: LiveConfig, hand: HandModel | HandModels | None = None):
        self.config = config
        self.key_expr = keys.rig_all(config.rig)
        self.context = foxglove.Context()
        self._listener = _Listener()
        self.server = foxglove.start_server(
            name=f"handtrack {config.rig}", host=config.host, port=config.port, context=self.context,
            server_listener=self._listener, message_backlog_size=config.backlog)
        self.view = FoxgloveView(hand if hand is not None else HandModels(),
                                 annotation_hold_ns=int(config.annotation_hold_s * 1e9),
                                 match_tolerance_ns=int(config.match_tolerance_s * 1e9),
                                 defer_annotations=True)
        self._channels: dict[str, foxglove.Channel] = {}
        self._queue: queue.Queue = queue.Queue(maxsize=config.queue_size)
        self._lock = threading.Lock()
        self.received = 0
        self.dropped = DropCounter(log_interval_s=_LOG_INTERVAL_S)
        self.invalid = 0
        self.view_errors = 0
        self.published = 0
        self._error_log = DropCounter(log_interval_s=_LOG_INTERVAL_S)
        self._sub: Any = None
        self._stats_channel = foxglove.Channel(STATS_TOPIC, schema=LIVE_STATS_SCHEMA, context=self.context)
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def viewers(self) -> int:
        return self._listener.viewers

    # -- producer side (Zenoh threads): only enqueue --------------------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        self.enqueue(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

    def enqueue(self, key: str, payload: bytes, t_recv_ns: int) -> bool:
        with self._lock:
            self.received += 1
        try:
            self._queue.put_nowait((key, payload, t_recv_ns))
            return True
        except queue.Full:
            total = self.dropped.add(key)
            if self.dropped.log_due(key) is not None:
                log.warning("conversion queue full: dropped a sample of %s [%d dropped on this key]", key,
                            total)
            return False

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self, session: zenoh.Session) -> None:
        self._sub = session.declare_subscriber(self.key_expr, self.on_sample)

    def stop(self) -> dict[str, Any]:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except zenoh.ZError:
                pass
            self._sub = None
        while self._thread.is_alive():
            try:
                self._queue.put(_STOP, timeout=0.1)
                break
            except queue.Full:
                continue
        self._thread.join(5.0)
        self.server.stop()
        return self.stats()

    # -- worker thread ------------------------------------------------------------------------
    def _run(self) -> None:
        cfg = self.config
        next_static = next_stats = time.monotonic()
        while True:
            now = time.monotonic()
            try:
                item = self._queue.get(timeout=max(0.0, min(next_static, next_stats, now + 0.1) - now))
            except queue.Empty:
                item = None
            if item is _STOP:
                return
            try:
                if item is not None:
                    self._handle(*item)
                self._publish(self.view.poll(time.time_ns()))
                now = time.monotonic()
                if now >= next_static:
                    t = self.view.clock.map(time.time_ns())
                    if t is not None:
                        self._publish(self.view.static_outputs(t))
                    next_static = now + cfg.static_period_s
                if now >= next_stats:
                    t_now = time.time_ns()
                    t_log = self.view.clock.map(t_now)  # on the capture clock, like every view message
                    self._stats_channel.log(self.stats(), log_time=t_now if t_log is None else t_log)
                    next_stats = now + cfg.stats_period_s
            except Exception as exc:  # a view bug must not stop the server
                self.view_errors += 1
                if self._error_log.log_due("view_error") is not None:
                    log.exception("cannot build the live view: %s", exc)

    def _handle(self, key: str, payload: bytes, t_recv_ns: int) -> None:
        try:
            parsed = keys.parse_key(key)
            kind = parsed.kind
            if kind not in MSG_TYPE_BY_KIND or kind is KeyKind.ALIVE_CAM:
                raise ValueError("not a stream key")
            msg = decode(payload, MSG_TYPE_BY_KIND[kind])
            hand_id = getattr(msg, "hand_id", None)
            if parsed.hand_id is not None and hand_id not in (None, parsed.hand_id):
                raise ValueError(f"hand_id {hand_id!r} on the key of hand {parsed.hand_id!r}")
        except (ValueError, MessageError) as exc:
            self.invalid += 1
            if self._error_log.log_due(f"invalid|{key}") is not None:
                log.warning("not shown: invalid sample on %s: %s [%d invalid]", key, exc, self.invalid)
            return
        self._publish(self.view.on_message(msg, t_recv_ns, parsed.hand_id))

    def _channel(self, out: Output) -> foxglove.Channel:
        ch = self._channels.get(out.topic)
        if ch is None:
            info = schema_of(out)
            schema = foxglove.Schema(name=info.name, encoding=info.encoding, data=info.data)
            ch = foxglove.Channel(out.topic, message_encoding=info.message_encoding, context=self.context,
                                  schema=schema)
            self._channels[out.topic] = ch
        return ch

    def _publish(self, outputs: list[Output]) -> None:
        for out in outputs:
            ch = self._channel(out)  # advertised even without viewers, so a viewer can subscribe
            if ch.has_sinks():  # else no viewer subscribes: not even serialized
                ch.log(encode(out), log_time=int(out.log_time_ns))
                self.published += 1

    def stats(self) -> dict[str, Any]:
        with self._lock:
            received = self.received
        return {"t_ns": time.time_ns(), "received": received, "dropped": self.dropped.total,
                "invalid": self.invalid, "view_errors": self.view_errors, "published": self.published,
                "queue_depth": self._queue.qsize(), "viewers": self.viewers}


# --- CLI -------------------------------------------------------------------------------------

_DESCRIPTION = """\
Serve a running rig live to Foxglove: the same view as a recording (images with annotations,
the 3-D skeleton with camera frames, joint plots, diagnostics, fusion status) over Foxglove's
WebSocket protocol. In Foxglove: Open connection -> Foxglove WebSocket -> ws://localhost:8765,
then import the layout deploy/foxglove/handtrack-layout.json.

Any number of viewers may connect; a slow viewer loses its own oldest messages and never
slows the rig. Binds 127.0.0.1 (this machine only) unless --host says otherwise.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="handtrack-live", description=_DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--host", default=DEFAULT_HOST,
                   help="address to bind (127.0.0.1); another address, e.g. 0.0.0.0, opens the view to "
                        "the network, without authentication (a warning is logged)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"TCP port ({DEFAULT_PORT}; 0: any free port)")
    p.add_argument("--hand", action="append", default=None, metavar="FILE", help=HAND_HELP)
    p.add_argument("--queue-size", type=int, default=256, metavar="N",
                   help="conversion queue bound in messages (256); beyond, samples are dropped and counted")
    p.add_argument("--backlog", type=int, default=256, metavar="N",
                   help="per-viewer queue in messages (256); a viewer that falls behind loses its oldest")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                   type=str.upper, help="log verbosity (INFO)")
    add_zenoh_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if not 0 <= args.port <= 65535:
        print(f"handtrack-live: error: --port: expected 0..65535, got {args.port}", file=sys.stderr)
        return 2
    if args.queue_size < 1 or args.backlog < 1:
        print("handtrack-live: error: --queue-size and --backlog must be >= 1", file=sys.stderr)
        return 2
    try:
        zconf = zenoh_config_from_args(args)
        hand = HandModels.load(args.hand)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"handtrack-live: error: {exc}", file=sys.stderr)
        return 2
    if args.host not in LOOPBACK_HOSTS:
        log.warning("binding %s: the live view (camera images included) is open to the network, "
                    "without authentication", args.host)
    config = LiveConfig(rig=args.rig_name, host=args.host, port=args.port, queue_size=args.queue_size,
                        backlog=args.backlog)
    try:
        server = LiveServer(config, hand)
    except Exception as exc:  # the SDK raises on a port in use or an address it cannot bind
        print(f"handtrack-live: error: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    stop_on_signals(stop, log)
    try:
        with open_session(zconf) as session:
            server.start(session)
            log.info("serving %s on ws://%s:%d (Foxglove: Open connection -> Foxglove WebSocket)",
                     server.key_expr, args.host if args.host != "0.0.0.0" else "localhost", server.port)
            while not stop.wait(0.2):
                pass
            stats = server.stop()
    except TransportError as exc:
        server.stop()
        print(f"handtrack-live: error: {exc}", file=sys.stderr)
        return 2
    log.info("stopped: received %d, dropped %d, invalid %d, published %d", stats["received"],
             stats["dropped"], stats["invalid"], stats["published"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
