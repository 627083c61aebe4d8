"""A minimal Foxglove WebSocket protocol client for tests and benches.

The protocol is `foxglove.websocket.v1`; foxglove-sdk 0.30 servers accept it only under its
new name `foxglove.sdk.v1` (the same messages), so the client offers both names.

Connects with the `websockets` package, reads `serverInfo` and `advertise`, subscribes to
topics and decodes each binary message-data frame with the channel's advertised schema:
protobuf through a message class built from the advertised FileDescriptorSet, JSON as is.
Runs its receive loop on a thread; `delay_s` sleeps after every message (a slow viewer).
"""

from __future__ import annotations

import base64
import json
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
OP_MESSAGE_DATA = 0x01


@dataclass
class Received:
    topic: str
    log_time_ns: int
    t_rx_ns: int
    data: bytes


@dataclass
class Channel:
    id: int
    topic: str
    encoding: str
    schema_name: str
    schema_encoding: str
    schema: bytes  # decoded: a serialized FileDescriptorSet or JSON schema text


def protobuf_class(schema_name: str, fds_bytes: bytes):
    """A message class for `schema_name` from a serialized FileDescriptorSet (own pool)."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(fds_bytes)
    pool = descriptor_pool.DescriptorPool()
    pending = {fd.name: fd for fd in fds.file}

    def add(name: str) -> None:  # dependencies first
        fd = pending.pop(name, None)
        if fd is not None:
            for dep in fd.dependency:
                add(dep)
            pool.Add(fd)

    while pending:
        add(next(iter(pending)))
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


@dataclass
class FoxgloveClient:
    url: str
    delay_s: float = 0.0
    keep_data: bool = True
    server_info: dict[str, Any] = field(default_factory=dict)
    channels: dict[str, Channel] = field(default_factory=dict)
    received: list[Received] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._ws = connect(self.url, subprotocols=SUBPROTOCOLS, max_size=None, open_timeout=5,
                           legacy=True)
        self._lock = threading.Lock()
        self._subs: dict[int, str] = {}
        self._next_sub = 1
        self._classes: dict[str, Any] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def subprotocol(self) -> str | None:
        return self._ws.subprotocol

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                try:
                    frame = self._ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                t_rx = time.time_ns()
                if isinstance(frame, str):
                    self._on_text(json.loads(frame))
                elif frame and frame[0] == OP_MESSAGE_DATA:
                    sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                    with self._lock:
                        topic = self._subs.get(sub_id)
                        if topic is not None:
                            self.received.append(Received(topic, log_time, t_rx,
                                                          bytes(frame[13:]) if self.keep_data else b""))
                    if self.delay_s:
                        time.sleep(self.delay_s)
        except ConnectionClosed:
            pass

    def _on_text(self, msg: dict[str, Any]) -> None:
        with self._lock:
            if msg.get("op") == "serverInfo":
                self.server_info = msg
            elif msg.get("op") == "advertise":
                for ch in msg["channels"]:
                    enc = ch.get("schemaEncoding", "")
                    schema = ch["schema"]
                    raw = base64.b64decode(schema) if enc == "protobuf" else schema.encode()
                    self.channels[ch["topic"]] = Channel(ch["id"], ch["topic"], ch["encoding"],
                                                         ch["schemaName"], enc, raw)
            elif msg.get("op") == "unadvertise":
                ids = set(msg["channelIds"])
                self.channels = {t: c for t, c in self.channels.items() if c.id not in ids}

    def wait_topics(self, topics, timeout_s: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if all(t in self.channels for t in topics):
                    return True
            time.sleep(0.05)
        return False

    def subscribe(self, topics) -> None:
        subs = []
        with self._lock:
            for t in topics:
                sid = self._next_sub
                self._next_sub += 1
                self._subs[sid] = t
                subs.append({"id": sid, "channelId": self.channels[t].id})
        self._ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def messages(self, topic: str) -> list[Received]:
        with self._lock:
            return [r for r in self.received if r.topic == topic]

    def decode(self, r: Received) -> Any:
        ch = self.channels[r.topic]
        if ch.encoding == "json":
            return json.loads(r.data)
        cls = self._classes.get(ch.topic)
        if cls is None:
            cls = self._classes[ch.topic] = protobuf_class(ch.schema_name, ch.schema)
        return cls.FromString(r.data)

    def close(self) -> None:
        self._stop.set()
        try:
            self._ws.close()
        except Exception:  # already closed by the server
            pass
        self._thread.join(2.0)
