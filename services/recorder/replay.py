"""`recorder replay`: publish a recording's raw handtrack streams back into Zenoh.

Only the raw channels (message encoding `msgpack`, topic = the Zenoh key) are replayed,
byte for byte, in log-time order (the capture clock, see recorder.py), with their recorded
spacing divided by `rate` (0: as fast as possible); a multi-hand rig's per-hand keys
(`reference/pose/<hand_id>`, ...) as recorded. Fusion's own outputs (`fusion/pose` of
every hand, `fusion/status`) and gesture-service's are left out unless asked for, so a fusion service
listening on the same rig re-processes the recording instead of seeing the old poses.
Publishers keep each stream's priority; congestion control is BLOCK by default (a replay
is not a live camera: better to slow down than to lose samples), DROP on request.

The rig: the recorded keys' rig unless `as_rig` is given. When nothing subscribes to the
recorded rig but something subscribes to the default rig (a `fusion-service` started
without --rig-name), the replay goes there and says so in one line; when neither has a
subscriber, one line names the rig and the flag to pass.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh
from tqdm import tqdm

from common import keys
from common.keys import KeyKind
from common.transport import DEFAULT_RIG_NAME, QOS_BY_KIND, QoS, declare_publisher
from services.recorder.mcapio import (
    MSGPACK,
    CorruptChunkError,
    RecordingFileError,
    checked_messages,
    corrupt_chunk_advice,
    open_summary,
)

log = logging.getLogger("recorder")

# Outputs computed from the camera streams (fusion, and gesture-service from fusion's poses):
# replayed only with --include-fusion, so a re-processing session does not hear them twice.
FUSION_KINDS = frozenset({KeyKind.FUSION_POSE, KeyKind.FUSION_STATUS, KeyKind.GESTURE_EVENT,
                          KeyKind.GESTURE_STATE})
LINGER_S = 0.3  # after the last put, give Zenoh time to send what it has queued before closing
PREAMBLE_S = 0.2  # after announcing the cameras' info, before the first timed message


@dataclass
class ReplayOptions:
    rate: float = 1.0  # 0: as fast as possible
    loop: bool = False
    topics: tuple[str, ...] = ()  # key expressions; empty: every raw stream
    include_fusion: bool = False
    as_rig: str | None = None  # republish under this rig name instead of the recorded one
    congestion: str = "block"
    wait_s: float = 3.0  # wait this long for a matching subscriber before starting
    progress: bool = True


def _remap(topic: str, rig: str | None) -> str:
    if rig is None:
        return topic
    parts = topic.split("/")
    parts[1] = rig
    return "/".join(parts)


def select_topics(channels: list[tuple[str, str]], opts: ReplayOptions) -> tuple[list[str], list[str]]:
    """(topics to replay, reasons for the skipped ones) from (topic, message encoding) pairs."""
    patterns = []
    for p in opts.topics:
        try:
            patterns.append(zenoh.KeyExpr(p))
        except zenoh.ZError as exc:
            raise RecordingFileError(f"--topics: {p!r} is not a valid key expression "
                                     f"({str(exc).split(' at ')[0]})", 2) from None
    chosen, skipped = [], []
    for topic, encoding in sorted(set(channels)):
        if encoding != MSGPACK:
            continue
        try:
            parsed = keys.parse_key(topic)
        except ValueError:
            skipped.append(f"{topic} (not a handtrack key)")
            continue
        if patterns and not any(p.intersects(zenoh.KeyExpr(topic)) for p in patterns):
            continue
        if parsed.kind in FUSION_KINDS and not opts.include_fusion:
            skipped.append(f"{topic} (fusion or gesture output; --include-fusion replays it)")
            continue
        chosen.append(topic)
    return chosen, skipped


def recorded_rig(topics: list[str]) -> str:
    """The rig of the recorded keys (handtrack/<rig>/...); the most common one if they differ."""
    rigs = [t.split("/")[1] for t in topics]
    return max(sorted(set(rigs)), key=rigs.count)


def _declare(session: zenoh.Session, topics: list[str], rig: str | None, cc) -> dict:
    pubs = {}
    for topic in topics:
        live = QOS_BY_KIND[keys.parse_key(topic).kind]
        pubs[topic] = declare_publisher(session, _remap(topic, rig), QoS(cc, live.priority, live.express))
    return pubs


def _wait_matching(candidates: list[dict], wait_s: float, stop: threading.Event) -> int | None:
    """Index of the first publisher set with a matching subscriber, waiting up to `wait_s`."""
    deadline = time.monotonic() + wait_s
    while True:
        for i, pubs in enumerate(candidates):
            if any(p.matching for p in pubs.values()):
                return i
        if time.monotonic() >= deadline or stop.is_set():
            return None
        time.sleep(0.01)


def _announce_cameras(path, reader, pubs: dict, topics: list[str]) -> int:
    """Publish the first recorded info message of every replayed camera, before the timed
    replay; returns how many."""
    info_topics = [t for t in topics if keys.parse_key(t).kind == keys.KeyKind.INFO]
    seen: set[str] = set()
    if info_topics:
        for _schema, channel, message in checked_messages(
                path, reader.iter_messages(topics=info_topics, log_time_order=True)):
            if channel.topic not in seen:
                seen.add(channel.topic)
                pubs[channel.topic].put_payload(message.data)
            if len(seen) == len(info_topics):
                break
    return len(seen)


def replay(path: str | Path, session: zenoh.Session, opts: ReplayOptions,
           stop: threading.Event | None = None) -> int:
    """Publish the selected raw streams of `path`; returns the number of messages sent.

    Every chunk's CRC is checked as it is read; at a corrupt chunk the replay stops with a
    CorruptChunkError that says how many messages were sent."""
    stop = stop or threading.Event()
    f, reader, summary = open_summary(path, validate_crcs=True)
    try:
        channels = [(ch.topic, ch.message_encoding) for ch in summary.channels.values()]
        topics, skipped = select_topics(channels, opts)
        for s in skipped:
            log.info("not replayed: %s", s)
        if not topics:
            raw = sorted({t for t, e in channels if e == MSGPACK})
            raise RecordingFileError(f"{path}: no raw msgpack stream selected (raw streams in the file: "
                                     f"{', '.join(raw) if raw else 'none'})")
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        per_pass = sum(counts.get(cid, 0) for cid, ch in summary.channels.items() if ch.topic in topics)
        cc = zenoh.CongestionControl.BLOCK if opts.congestion == "block" else zenoh.CongestionControl.DROP
        rig = recorded_rig(topics)
        pubs = _declare(session, topics, opts.as_rig, cc)
        fallback = {} if opts.as_rig is not None or rig == DEFAULT_RIG_NAME else \
            _declare(session, topics, DEFAULT_RIG_NAME, cc)
        try:
            found = _wait_matching([pubs, fallback] if fallback else [pubs], opts.wait_s, stop)
            target = opts.as_rig or rig
            if found == 1:
                log.warning("replay: nothing subscribes to rig %r (the recording's rig) but rig %r has a "
                            "subscriber: publishing under handtrack/%s/... (--rig-name %s keeps the "
                            "recorded rig)", rig, DEFAULT_RIG_NAME, DEFAULT_RIG_NAME, rig)
                pubs, fallback = fallback, pubs
            elif found is None:
                other = f" nor of rig {DEFAULT_RIG_NAME!r}" if fallback else ""
                log.warning("replay: no subscriber of rig %r%s after %.1f s: start fusion-service --rig-name "
                            "%s, or pass --rig-name RIG to replay into rig RIG; publishing anyway",
                            target, other, opts.wait_s, target)
            for p in fallback.values():
                p.close()
            fallback = {}
            sent = _announce_cameras(path, reader, pubs, topics)
            if sent:  # a replay carries no liveliness: a fresh fusion learns every camera first
                time.sleep(PREAMBLE_S)
                sent = 0
            bar = tqdm(total=None if opts.loop else per_pass, unit="msg", desc="replay", file=sys.stderr,
                       disable=not opts.progress, mininterval=0.5, dynamic_ncols=True)
            with bar:
                while not stop.is_set():
                    start_mono = time.monotonic()
                    first_log: int | None = None
                    messages = checked_messages(path, reader.iter_messages(topics=topics,
                                                                           log_time_order=True))
                    try:
                        for _schema, channel, message in messages:
                            if first_log is None:
                                first_log = message.log_time
                            if opts.rate > 0:
                                delay = start_mono + (message.log_time - first_log) / 1e9 / opts.rate \
                                    - time.monotonic()
                                if delay > 0 and stop.wait(delay):
                                    break
                            if stop.is_set():
                                break
                            pubs[channel.topic].put_payload(message.data)
                            sent += 1
                            bar.update(1)
                    except CorruptChunkError as exc:
                        time.sleep(LINGER_S)
                        raise CorruptChunkError(f"{exc}; replay stopped there after {sent} messages. "
                                                f"{corrupt_chunk_advice(path)}") from None
                    if not opts.loop or first_log is None:
                        break
            time.sleep(LINGER_S)
            return sent
        finally:
            for p in (*pubs.values(), *fallback.values()):
                p.close()
    finally:
        f.close()


__all__ = ["ReplayOptions", "recorded_rig", "replay", "select_topics"]
