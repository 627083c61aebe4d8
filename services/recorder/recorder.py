"""The recording side: Zenoh samples -> bounded queue -> writer thread -> MCAP.

Zenoh callbacks only copy the payload and `put_nowait` it on a bounded `queue.Queue`
(bounded in messages and in bytes); when it is full the sample is dropped and counted
by key, so a slow disk never throttles a camera or fusion. The writer thread validates
each sample with the protocol codec: a valid handtrack message is written raw (exactly
the bytes received, message encoding `msgpack`) and as its Foxglove view; anything else
(garbage, a wrong type for its key, a camera message on another camera's key) is NOT
written and is counted as `invalid` by key and reason.

One timeline, the capture clock: the Foxglove view of a message with a t_capture_ns (frame,
features, reference and fused pose) is logged at it; everything else (every raw message,
the view of camera info and fusion status, the recorder's own stats and liveliness
records, the periodic calibration and camera /tf) at its receive time mapped onto the
capture clock (view.CaptureClock: receive time minus the delay of the least delayed recent
camera message), and what
arrives before the first timed message waits for it. So raw messages keep their receive
spacing (a frame delivered late stays late), which `recorder replay` reproduces, and a
replayed session recorded again lies on its original capture times. MCAP publish time is
the message's t_publish_ns. Counters (received, recorded,
dropped, invalid, seq gaps seen in each stream) go to `/recorder/stats` about once a
second and into a `handtrack.recorder` metadata record when the file is finished, so
`recorder info` shows them even after a crash.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from common import keys
from common.hand_model import HandModel
from common.keys import parse_stream_key
from common.messages import MAX_CAMERAS, FeaturesMsg, FrameMsg, MessageError, Reason, ReferencePoseMsg, decode
from common.transport import MSG_TYPE_BY_KIND, DropCounter, subscribe_alive
from services.recorder.mcapio import STATS_METADATA, STATS_TOPIC, McapSink, stats_to_metadata
from services.recorder.view import CaptureClock, FoxgloveView, HandModels, Output

log = logging.getLogger("recorder")

UNKNOWN_KEY = Reason.UNKNOWN_KEY.value  # a key under handtrack/<rig>/ that is not a stream key
# Per-key counters are bounded: unknown keys count under one topic, and beyond MAX_TOPICS keys
# (64 cameras x 3 streams + 3 rig streams fit) the rest under another, so a peer inventing
# keys cannot grow the recorder's tables.
UNKNOWN_KEYS_TOPIC = "(unknown keys)"
OTHER_KEYS_TOPIC = "(other keys)"
MAX_TOPICS = 256
MAX_HAND_KEYS = 64  # per-hand keys remembered for the stats (4 streams x 16 hands; a rig has 1-2)
ALIVE_TOPIC = "/recorder/alive"
_STOP = object()
_LOG_INTERVAL_S = 5.0
_MAX_HELD = 100_000  # untimed records waiting for the capture clock; beyond, logged at receive time


@dataclass
class RecorderConfig:
    out: Path
    rig: str = "default"
    chunk_size: int = 1 << 20  # bytes; chunks also close every flush_interval_s
    compression: str = "zstd"
    flush_interval_s: float = 0.5  # <= 1 s: a SIGKILL loses at most about this much
    queue_size: int = 4096  # messages
    queue_bytes: int = 512 << 20
    annotation_hold_s: float = 0.5
    match_tolerance_s: float = 0.001
    static_period_s: float = 1.0
    stats_period_s: float = 1.0
    raw_only: bool = False
    overwrite: bool = False
    fsync: bool = True


class Recorder:
    """Records every stream of one rig. `start(session)`, later `stop()`; or drive `enqueue` directly."""

    def __init__(self, config: RecorderConfig, hand: HandModel | HandModels | None = None):
        config.out = Path(config.out)
        self.config = config
        self.key_expr = keys.rig_all(config.rig)
        self._queue: queue.Queue = queue.Queue(maxsize=config.queue_size)
        self._lock = threading.Lock()
        self._queued_bytes = 0
        self._accepting = True
        self._stopped = False  # stop() called: late samples are after the recording, not drops
        self._abort = threading.Event()
        self.received = 0
        self.queue_max_depth = 0
        self.dropped = DropCounter(log_interval_s=_LOG_INTERVAL_S)
        self.invalid_by_topic: Counter[str] = Counter()
        self.invalid_by_reason: Counter[str] = Counter()
        self._invalid_log = DropCounter(log_interval_s=_LOG_INTERVAL_S)
        self.seq_gaps: Counter[str] = Counter()
        self._last_seq: dict[str, int] = {}
        self._cameras: set[str] = set()  # at most MAX_CAMERAS: every per-key table is bounded by it
        self.hands: dict[str, dict[str, str | None]] = {}  # per-hand key -> key_hand_id, hand_id, side
        self.recorded = 0
        self.view_errors = 0
        self.failed: BaseException | None = None
        self._final_file_bytes = 0
        self._started_ns = time.time_ns()
        self._started_mono = time.monotonic()
        self.sink = McapSink(config.out, chunk_size=config.chunk_size, compression=config.compression,
                             flush_interval_s=config.flush_interval_s, overwrite=config.overwrite,
                             fsync=config.fsync)
        self.sink.add_metadata("handtrack.recording", {
            "rig": config.rig, "key_expr": self.key_expr, "started_ns": str(self._started_ns),
            "protocol_version": "1", "raw_channels": "message encoding msgpack, topic = the Zenoh key",
            "invalid_policy": "samples that do not decode as a handtrack message are not written; "
                              "they are counted as invalid by key and reason"})
        self.clock = CaptureClock()
        # (kind, args, t_recv_ns): records whose log time waits for the capture clock
        self._held: list[tuple[str, tuple, int]] = []
        self.view = None if config.raw_only else FoxgloveView(
            hand if hand is not None else HandModels(),
            annotation_hold_ns=int(config.annotation_hold_s * 1e9),
            match_tolerance_ns=int(config.match_tolerance_s * 1e9), clock=self.clock)
        self._subs: list[Any] = []
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()

    # -- producer side (Zenoh threads) ----------------------------------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        self.enqueue(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

    def _on_alive(self, key: str, alive: bool) -> None:
        self._put(("alive", key, alive, time.time_ns()), 0, key)

    def enqueue(self, key: str, payload: bytes, t_recv_ns: int) -> bool:
        """Queue one sample for the writer; False (and counted as dropped under `key`) if full."""
        with self._lock:
            if self._stopped:  # after stop(): not part of the recording, not a drop
                return False
            self.received += 1
        return self._put(("sample", key, payload, t_recv_ns), len(payload), key)

    def _put(self, item: tuple, size: int, key: str) -> bool:
        with self._lock:
            if self._stopped:
                return False
            ok = self._accepting and self._queued_bytes + size <= self.config.queue_bytes
            if ok:
                self._queued_bytes += size
        if ok:
            try:
                self._queue.put_nowait(item)
            except queue.Full:
                ok = False
                with self._lock:
                    self._queued_bytes -= size
        if not ok:
            self._count_drop(key)
            return False
        depth = self._queue.qsize()
        if depth > self.queue_max_depth:
            self.queue_max_depth = depth
        return True

    @staticmethod
    def _label(table: Any, key: str) -> str:
        """`key`, or OTHER_KEYS_TOPIC once `table` counts MAX_TOPICS other keys."""
        return key if key in table or len(table) < MAX_TOPICS - 1 else OTHER_KEYS_TOPIC

    def _count_drop(self, key: str) -> None:
        key = self._label(self.dropped.counts(), key)
        total = self.dropped.add(key)
        unlogged = self.dropped.log_due(key)
        if unlogged is not None:
            more = f" (+{unlogged} since the last report)" if unlogged else ""
            log.warning("write queue full: dropped a sample of %s [%d dropped on this key]%s", key, total,
                        more)

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self, session: zenoh.Session) -> None:
        self._subs.append(session.declare_subscriber(self.key_expr, self.on_sample))
        self._subs.append(subscribe_alive(session, keys.alive_cams(self.config.rig), self._on_alive))

    def stop(self, timeout_s: float | None = None) -> dict[str, Any]:
        """Stop receiving, write everything queued, finish the file; the final counters.

        After `abort()` (a second Ctrl-C) what is still queued is dropped and counted instead.
        """
        for s in self._subs:
            try:
                s.undeclare()
            except zenoh.ZError:  # session already closed
                pass
        self._subs.clear()
        with self._lock:
            self._accepting = False
            self._stopped = True
        while self._thread.is_alive():  # (the queue may be full: the writer is emptying it)
            try:
                self._queue.put(_STOP, timeout=0.1)
                break
            except queue.Full:
                continue
        self._thread.join(timeout_s)
        return self.stats()

    def abort(self) -> None:
        self._abort.set()

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    # -- writer thread ------------------------------------------------------------------------
    def _run(self) -> None:
        cfg = self.config
        next_static = next_stats = time.monotonic()
        try:
            while True:
                now = time.monotonic()
                timeout = max(0.0, min(next_stats, next_static, now + 0.1) - now)
                try:
                    item = self._queue.get(timeout=timeout)
                except queue.Empty:
                    item = None
                if item is _STOP:
                    self._drain_into_file()
                    break
                if item is not None:
                    if item[0] == "sample":
                        with self._lock:
                            self._queued_bytes -= len(item[2])
                    if self._abort.is_set():
                        self._count_drop(item[1])
                    else:
                        self._handle(item)
                now = time.monotonic()
                self.sink.maybe_flush(now)
                if self.view is not None:
                    self._write_outputs(self.view.poll(time.time_ns()))
                if now >= next_static:
                    t_static = self.clock.map(time.time_ns())
                    if self.view is not None and t_static is not None:
                        self._write_outputs(self.view.static_outputs(t_static))
                    next_static = now + cfg.static_period_s
                if now >= next_stats:
                    self._write_untimed("json", (STATS_TOPIC, "handtrack.RecorderStats", self.stats()),
                                        time.time_ns())
                    next_stats = now + cfg.stats_period_s
                if self.sink.sync_error is not None:
                    raise self.sink.sync_error
            if self.view is not None:
                self._write_outputs(self.view.flush())
            final = self.stats()
            self._write_untimed("json", (STATS_TOPIC, "handtrack.RecorderStats", final), time.time_ns())
            self._release_held(force=True)
            self.sink.add_metadata(STATS_METADATA, stats_to_metadata(final, {
                "clean_shutdown": "true", "stopped_ns": str(time.time_ns()), "rig": cfg.rig}))
        except BaseException as exc:  # disk full, I/O error: reported by the CLI, samples counted as dropped
            self.failed = exc
            log.error("recording to %s failed: %s: %s", cfg.out, type(exc).__name__, exc)
            with self._lock:
                self._accepting = False
            self._drain_as_dropped()
        finally:
            try:
                self.sink.close()
            except Exception as exc:  # e.g. the disk is full: the chunks already flushed stay readable
                if self.failed is None:
                    self.failed = exc
                log.error("cannot finish %s: %s", cfg.out, exc)
            try:
                self._final_file_bytes = cfg.out.stat().st_size
            except OSError:
                pass

    def _drain_into_file(self) -> None:
        """Samples a callback queued while the stop sentinel was being queued: write them too."""
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            if item is not _STOP:
                if item[0] == "sample":
                    with self._lock:
                        self._queued_bytes -= len(item[2])
                self._handle(item)

    def _drain_as_dropped(self) -> None:
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            if item is not _STOP:
                self._count_drop(item[1])

    def _handle(self, item: tuple) -> None:
        if item[0] == "alive":
            _, key, alive, t_ns = item
            try:
                cam_id = keys.parse_key(key).cam_id
            except ValueError:
                cam_id = None
            self._write_untimed("json", (ALIVE_TOPIC, "handtrack.Liveliness",
                                         {"key": key, "cam_id": cam_id, "alive": alive}), t_ns)
            return
        _, key, payload, t_recv = item
        decoded = self._decode(key, payload, t_recv)
        if decoded is None:
            return
        msg, key_hand_id = decoded
        seq = getattr(msg, "seq", None)
        t_capture = getattr(msg, "t_capture_ns", None)
        if t_capture is not None and not self.clock.known:
            self.clock.observe(t_capture, t_recv)
        raw = (self.sink.raw_channel(key, msg.TYPE.value), payload, getattr(msg, "t_publish_ns", t_recv),
               0 if seq is None else seq)
        self._write_untimed("raw", raw, t_recv)  # (mapped before this message moves the clock)
        if self.view is None and isinstance(msg, (FrameMsg, FeaturesMsg, ReferencePoseMsg)):
            self.clock.observe(msg.t_capture_ns, t_recv)  # (else the view observes them)
        self.recorded += 1
        if seq is not None:
            last = self._last_seq.get(key)
            if last is not None and seq > last + 1:
                self.seq_gaps[key] += seq - last - 1
            self._last_seq[key] = seq
        if self.view is not None:
            try:
                outputs = self.view.on_message(msg, t_recv, key_hand_id)
            except Exception as exc:  # a view bug must not lose the raw stream
                self.view_errors += 1
                if self._invalid_log.log_due("view_error") is not None:
                    log.exception("cannot build the Foxglove view of %s (raw message kept): %s", key, exc)
                return
            self._write_outputs(outputs)
        self._release_held()

    def _write_raw(self, raw: tuple, log_time_ns: int) -> None:
        channel_id, payload, t_publish, seq = raw
        self.sink.write(channel_id, payload, log_time_ns, t_publish, seq)

    def _write_untimed(self, kind: str, args: tuple, t_recv_ns: int) -> None:
        """Write a record without a capture time at its receive time on the capture clock, or
        hold it until that clock is known."""
        t = self.clock.map(t_recv_ns)
        if t is None and len(self._held) < _MAX_HELD:
            self._held.append((kind, args, t_recv_ns))
            return
        self._write_record(kind, args, t_recv_ns if t is None else t)

    def _write_record(self, kind: str, args: tuple, log_time_ns: int) -> None:
        if kind == "raw":
            self._write_raw(args, log_time_ns)
        else:
            topic, schema, doc = args
            self.sink.write_json(topic, schema, doc, log_time_ns)

    def _release_held(self, force: bool = False) -> None:
        if not self._held or not (force or self.clock.known):
            return
        held, self._held = self._held, []
        for kind, args, t_recv in held:
            t = self.clock.map(t_recv)
            self._write_record(kind, args, t_recv if t is None else t)

    def _decode(self, key: str, payload: bytes, t_recv_ns: int):
        """(message, the key's /<hand_id> chunk or None), or None (counted): the same checks as
        every consumer (common.transport), and a hand's message on another hand's key is a
        key_mismatch (docs/protocol.md, "Hands")."""
        try:
            parsed = parse_stream_key(key)
        except ValueError as exc:
            self._count_invalid(UNKNOWN_KEYS_TOPIC, UNKNOWN_KEY, str(exc))
            return None
        if parsed.cam_id is not None and parsed.cam_id not in self._cameras \
                and len(self._cameras) >= MAX_CAMERAS:
            self._count_invalid(key, Reason.TOO_MANY_CAMERAS.value,
                                f"already recording {MAX_CAMERAS} cameras (the protocol's cap)")
            return None
        try:
            msg = decode(payload, MSG_TYPE_BY_KIND[parsed.kind], key_cam_id=parsed.cam_id, now_ns=t_recv_ns)
        except MessageError as exc:
            self._count_invalid(key, exc.reason.value, exc.detail)
            return None
        hand_id = getattr(msg, "hand_id", None)
        if parsed.hand_id is not None and hand_id is not None and hand_id != parsed.hand_id:
            self._count_invalid(key, Reason.KEY_MISMATCH.value,
                                f"hand_id {hand_id!r} on the key of hand {parsed.hand_id!r}")
            return None
        if parsed.cam_id is not None:
            self._cameras.add(parsed.cam_id)
        if parsed.kind in keys.HAND_KINDS:
            self._note_hand(key, parsed.hand_id, msg)
        return msg, parsed.hand_id

    def _note_hand(self, key: str, key_hand_id: str | None, msg) -> None:
        """Remember each per-hand key's hand (hand_id, side) for the stats and `recorder info`."""
        if key not in self.hands and len(self.hands) >= MAX_HAND_KEYS:
            return
        seen = self.hands.setdefault(key, {"key_hand_id": key_hand_id, "hand_id": None, "side": None})
        for f in ("hand_id", "side"):
            value = getattr(msg, f, None)
            if value is not None:
                seen[f] = value

    def _count_invalid(self, key: str, reason: str, detail: str) -> None:
        key = self._label(self.invalid_by_topic, key)
        self.invalid_by_topic[key] += 1
        self.invalid_by_reason[reason] += 1
        unlogged = self._invalid_log.log_due(f"{key}|{reason}")
        if unlogged is not None:
            more = f" (+{unlogged} since the last report)" if unlogged else ""
            log.warning("not recorded: invalid sample on %s: %s: %s [%d invalid on this key]%s", key, reason,
                        detail, self.invalid_by_topic[key], more)

    def _write_outputs(self, outputs: list[Output]) -> None:
        for out in outputs:
            if out.json_schema is None:
                self.sink.write_protobuf(out.topic, out.message, out.log_time_ns)
            else:
                self.sink.write_json(out.topic, out.json_schema, out.message, out.log_time_ns)

    # -- counters -------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Cumulative counters (the /recorder/stats document)."""
        uptime = max(time.monotonic() - self._started_mono, 1e-9)
        with self._lock:
            received, queued_bytes = self.received, self._queued_bytes
        file_bytes = self.sink.file_bytes if not self.sink.closed else self._final_file_bytes
        dropped = self.dropped.counts()
        return {
            "t_ns": time.time_ns(), "uptime_s": uptime, "received": received, "recorded": self.recorded,
            "dropped": sum(dropped.values()), "invalid": sum(self.invalid_by_topic.values()),
            "queue_depth": self._queue.qsize(), "queue_max_depth": self.queue_max_depth,
            "queue_bytes": queued_bytes, "file_bytes": file_bytes,
            "write_mb_per_s": file_bytes / uptime / 1e6,
            "view_errors": self.view_errors, "dropped_by_topic": dict(sorted(dropped.items())),
            "invalid_by_topic": dict(sorted(self.invalid_by_topic.items())),
            "invalid_by_reason": dict(sorted(self.invalid_by_reason.items())),
            "seq_gaps_by_topic": dict(sorted(self.seq_gaps.items())),
            "hands_by_topic": {k: dict(v) for k, v in sorted(self.hands.items())},
        }


def summary_line(stats: dict[str, Any], path: Path) -> str:
    parts = [f"recorded {stats['recorded']} messages of {stats['received']} received to {path}"]
    dropped, invalid = stats["dropped"], stats["invalid"]
    parts.append(f"dropped {dropped}" + (f" {stats['dropped_by_topic']}" if dropped else ""))
    parts.append(f"invalid {invalid}" + (f" {stats['invalid_by_topic']}" if invalid else ""))
    gaps = sum(stats["seq_gaps_by_topic"].values())
    parts.append(f"seq gaps {gaps}" + (f" {stats['seq_gaps_by_topic']}" if gaps else ""))
    return "; ".join(parts)


__all__ = ["Recorder", "RecorderConfig", "summary_line"]
