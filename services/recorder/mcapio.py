"""MCAP file handling of the recorder: a crash-safe chunked writer, `info` and `recover`.

Writing (`McapSink`): one mcap `Writer` for every channel of a recording, whatever its
encoding: raw handtrack messages (`msgpack`, schema encoding "" = no schema language,
schema name `handtrack.<type>`), Foxglove protobuf views (schema encoding `protobuf`,
the FileDescriptorSet built by mcap-protobuf-support) and JSON diagnostics (schema
encoding `jsonschema`). Crash safety: chunks are closed when they outgrow `chunk_size`
AND at least every `flush_interval_s`; after each timed close the file is flushed to the
OS and fsync'ed by a helper thread (so a slow disk stalls neither the writer nor Zenoh).
A SIGKILL therefore loses at most the last `flush_interval_s` of data plus what was still
queued; `recover_file` rewrites every complete chunk of such a file into an indexed one.

Reading: `open_summary` reads a finished file's summary (clear `RecordingFileError`
otherwise); `scan_records` walks any file record by record and stops at the first
incomplete one, which is what `recover` needs. No zenoh here.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import mcap
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    Schema,
)
from mcap.stream_reader import MAGIC_SIZE, StreamReader, breakup_chunk
from mcap.summary import Summary
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from services.recorder.jsonschemas import SCHEMAS

log = logging.getLogger("recorder")

RECORDER_VERSION = "1"
LIBRARY = f"handtrack-recorder {RECORDER_VERSION}; python mcap {mcap.__version__}"
MAGIC = b"\x89MCAP0\r\n"

MSGPACK = "msgpack"  # message encoding of the raw streams, exactly the bytes received from Zenoh
PROTOBUF = "protobuf"
JSON = "json"
JSONSCHEMA = "jsonschema"
RAW_SCHEMA_PREFIX = "handtrack."  # raw schema names: handtrack.frame, handtrack.features, ...
RAW_CHANNEL_METADATA = {
    "protocol": "handtrack wire protocol v1, one msgpack map per message (docs/protocol.md)",
    "zenoh_encoding": "application/msgpack",
}
STATS_TOPIC = "/recorder/stats"
STATS_METADATA = "handtrack.recorder"  # metadata record written when a recording is finished
RECOVERY_METADATA = "handtrack.recovery"
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class RecordingFileError(Exception):
    """A recording is missing, not MCAP, corrupt or unfinished; the text says what to do.

    `exit_code`: 2 for a missing / unusable path (a usage error), 1 for a bad file.
    """

    def __init__(self, text: str, exit_code: int = 1):
        super().__init__(text)
        self.exit_code = exit_code


# --- writing ---------------------------------------------------------------------------------


def close_open_chunk(writer: Writer) -> None:
    """Write the chunk in progress (if it holds a message) to the writer's stream.

    `Writer.flush()` (public API of mcap 1.6, which pyproject pins) finishes the open chunk
    and flushes the stream; tests/test_recorder.py checks that a timed close really writes
    the chunk.
    """
    writer.flush()


def _require_writer_flush() -> None:
    if not callable(getattr(Writer, "flush", None)):
        raise RecordingFileError(f"the installed python mcap {mcap.__version__} has no Writer.flush(); "
                                 f"install the pinned version (pip install -e ., or make venv)", 2)


class _Syncer(threading.Thread):
    """fsync()s a file descriptor whenever asked, off the writer thread."""

    def __init__(self, fd: int):
        super().__init__(name="recorder-fsync", daemon=True)
        self._fd = fd
        self._wake = threading.Event()
        self._stop_flag = False
        self.error: OSError | None = None
        self.syncs = 0

    def request(self) -> None:
        self._wake.set()

    def run(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()
            if self._stop_flag:
                return
            try:
                os.fsync(self._fd)
                self.syncs += 1
            except OSError as exc:  # reported by the sink; a failing fsync must not kill the thread
                self.error = exc

    def stop(self) -> None:
        self._stop_flag = True
        self._wake.set()
        self.join()


class McapSink:
    """A chunked MCAP file being written: channels by topic, timed chunk closes, fsync.

    Not thread-safe: one writer thread owns it.
    """

    def __init__(self, path: str | Path, *, chunk_size: int = 1 << 20, compression: str = "zstd",
                 flush_interval_s: float = 0.5, overwrite: bool = False, fsync: bool = True):
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression: expected one of {sorted(COMPRESSIONS)}, got {compression!r}")
        self.path = Path(path)
        _require_writer_flush()
        try:
            self._file: IO[bytes] = open(self.path, "wb" if overwrite else "xb")
        except FileExistsError:
            raise RecordingFileError(f"{self.path}: already exists (use --overwrite to replace it)", 2) \
                from None
        except OSError as exc:
            raise RecordingFileError(f"{self.path}: cannot create: {exc.strerror or exc}", 2) from None
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=COMPRESSIONS[compression])
        self._writer.start(profile="", library=LIBRARY)
        self.flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self._syncer = _Syncer(self._file.fileno()) if fsync else None
        if self._syncer is not None:
            self._syncer.start()
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[str, tuple[int, str, str]] = {}  # topic -> (id, encoding, schema name)
        self.messages = 0
        self.timed_flushes = 0
        self.closed = False

    # -- channels
    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        key = (name, encoding, bytes(data))
        if key not in self._schemas:
            self._schemas[key] = self._writer.register_schema(name=name, encoding=encoding, data=bytes(data))
        return self._schemas[key]

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, schema_name: str,
                         metadata: dict[str, str] | None = None) -> int:
        known = self._channels.get(topic)
        if known is not None:
            if known[1:] != (message_encoding, schema_name):
                raise ValueError(f"topic {topic!r} is {known[1]} {known[2]}, "
                                 f"cannot also be {message_encoding} {schema_name}")
            return known[0]
        cid = self._writer.register_channel(topic=topic, message_encoding=message_encoding,
                                            schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels[topic] = (cid, message_encoding, schema_name)
        return cid

    def channel_id(self, topic: str) -> int | None:
        known = self._channels.get(topic)
        return None if known is None else known[0]

    def raw_channel(self, topic: str, msg_type: str) -> int:
        cid = self.channel_id(topic)
        if cid is not None:
            return cid
        name = RAW_SCHEMA_PREFIX + msg_type
        return self.register_channel(topic, MSGPACK, self.register_schema(name, "", b""), name,
                                     RAW_CHANNEL_METADATA)

    def protobuf_channel(self, topic: str, message_class: Any) -> int:
        cid = self.channel_id(topic)
        if cid is not None:
            return cid
        name = message_class.DESCRIPTOR.full_name
        data = build_file_descriptor_set(message_class).SerializeToString()
        return self.register_channel(topic, PROTOBUF, self.register_schema(name, PROTOBUF, data), name)

    def json_channel(self, topic: str, schema_name: str) -> int:
        cid = self.channel_id(topic)
        if cid is not None:
            return cid
        data = json.dumps(SCHEMAS[schema_name], sort_keys=True).encode()
        return self.register_channel(topic, JSON, self.register_schema(schema_name, JSONSCHEMA, data),
                                     schema_name)

    # -- messages
    def write(self, channel_id: int, data: bytes, log_time_ns: int, publish_time_ns: int | None = None,
              sequence: int = 0) -> None:
        publish = log_time_ns if publish_time_ns is None else publish_time_ns
        self._writer.add_message(channel_id=channel_id, log_time=int(log_time_ns), data=data,
                                 publish_time=int(publish), sequence=int(sequence) & 0xFFFFFFFF)
        self.messages += 1

    def write_protobuf(self, topic: str, message: Any, log_time_ns: int) -> None:
        self.write(self.protobuf_channel(topic, type(message)), message.SerializeToString(), log_time_ns)

    def write_json(self, topic: str, schema_name: str, obj: Any, log_time_ns: int) -> None:
        data = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
        self.write(self.json_channel(topic, schema_name), data, log_time_ns)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    # -- durability
    @property
    def file_bytes(self) -> int:
        return self._file.tell()

    @property
    def sync_error(self) -> OSError | None:
        return None if self._syncer is None else self._syncer.error

    def maybe_flush(self, now_mono: float | None = None) -> bool:
        """Close the open chunk and flush + fsync if `flush_interval_s` has passed."""
        now = time.monotonic() if now_mono is None else now_mono
        if now - self._last_flush < self.flush_interval_s:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        close_open_chunk(self._writer)
        self._file.flush()
        if self._syncer is not None:
            self._syncer.request()
        self._last_flush = time.monotonic()
        self.timed_flushes += 1

    def close(self) -> None:
        """Write the summary and index (`finish`), fsync and close. Idempotent."""
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.finish()
            self._file.flush()
            if self._syncer is not None:
                self._syncer.stop()
                os.fsync(self._file.fileno())
        finally:
            self._file.close()


# --- reading -----------------------------------------------------------------------------------


def _open_mcap(path: str | Path) -> tuple[IO[bytes], int]:
    """The file opened for reading and its size; RecordingFileError unless it starts like MCAP."""
    p = Path(path)
    if not p.exists():
        raise RecordingFileError(f"{p}: no such file", 2)
    if not p.is_file():
        raise RecordingFileError(f"{p}: not a regular file", 2)
    try:
        f = open(p, "rb")
    except OSError as exc:
        raise RecordingFileError(f"{p}: cannot open: {exc.strerror or exc}", 2) from None
    size = p.stat().st_size
    head = f.read(MAGIC_SIZE)
    if head != MAGIC:
        f.close()
        what = "empty" if size == 0 else "does not start with the MCAP magic bytes"
        raise RecordingFileError(f"{p}: not an MCAP file ({what})")
    f.seek(0)
    return f, size


_SCAN_FOR_ERRORS_MAX_BYTES = 1 << 30  # an error message is not worth reading more than this


def _unfinished_text(path: Path, f: IO[bytes], size: int, why: str) -> str:
    held = "complete chunks"
    if size <= _SCAN_FOR_ERRORS_MAX_BYTES:
        scan = scan_records(f, size, decode_chunks=False)
        chunks = sum(1 for r in scan.records() if isinstance(r, Chunk))
        held = f"{chunks} complete chunks in its first {scan.complete_bytes} of {size} bytes"
    return (f"{path}: not a finished MCAP file: {why}. The recording was probably killed, or the file is "
            f"truncated or corrupt. It holds {held}; `recorder recover {path} FIXED.mcap` rewrites them "
            f"into a readable, indexed file.")


def open_summary(path: str | Path, validate_crcs: bool = False) -> tuple[IO[bytes], SeekingReader, Summary]:
    """(open file, reader, summary) of a finished recording; RecordingFileError otherwise.
    `validate_crcs`: the reader checks each chunk's CRC as it reads it (see `checked_messages`)."""
    p = Path(path)
    f, size = _open_mcap(p)
    try:
        f.seek(max(size - MAGIC_SIZE, 0))
        if size < 2 * MAGIC_SIZE + 1 + 8 or f.read(MAGIC_SIZE) != MAGIC:
            raise RecordingFileError(_unfinished_text(p, f, size, "it does not end with a footer"))
        f.seek(0)
        reader = SeekingReader(f, record_size_limit=size, validate_crcs=validate_crcs)
        try:
            summary = reader.get_summary()
        except (McapError, EndOfFile, struct.error, ValueError, UnicodeDecodeError) as exc:
            raise RecordingFileError(_unfinished_text(p, f, size, f"its footer or summary is unreadable "
                                                                  f"({type(exc).__name__}: {exc})")) from None
        if summary is None or summary.statistics is None:
            raise RecordingFileError(_unfinished_text(p, f, size, "it has no summary section"))
        return f, reader, summary
    except BaseException:
        f.close()
        raise


class CorruptChunkError(RecordingFileError):
    """A chunk of a finished file fails its CRC or does not decompress (exit code 1)."""


def corrupt_chunk_advice(path: str | Path) -> str:
    return (f"`recorder recover {path} FIXED.mcap` rewrites every readable chunk into a new file, "
            f"skipping the corrupt ones")


def checked_messages(path: str | Path, messages: Iterator[Any]) -> Iterator[Any]:
    """`messages` (a reader's iter_messages) with any read failure of a chunk (CRC mismatch,
    decompression error, a broken record inside it) raised as a CorruptChunkError."""
    while True:
        try:
            item = next(messages)
        except StopIteration:
            return
        except Exception as exc:  # zstd / lz4 / CRC / record errors all mean a damaged chunk
            raise CorruptChunkError(f"{path}: corrupt chunk ({type(exc).__name__}: {exc})") from None
        yield item


@dataclass
class Scan:
    """Result of a tolerant linear read (`scan_records`)."""

    complete_bytes: int = 0  # offset just after the last complete record
    bad_chunks: int = 0  # complete chunk records whose content failed its CRC or decompression
    bad_chunk_errors: list[str] = field(default_factory=list)
    stop_reason: str | None = None  # why reading stopped before a footer (None: footer reached)
    footer: bool = False
    _f: IO[bytes] | None = None
    _size: int = 0
    _decode: bool = True

    def records(self) -> Iterator[McapRecord]:
        """Every complete record in file order; chunks are opened (unless decode_chunks=False)."""
        f = self._f
        assert f is not None
        f.seek(0)
        it = StreamReader(f, emit_chunks=True, record_size_limit=max(self._size, 1)).records
        while True:
            try:
                record = next(it)
            except StopIteration:
                break
            except EndOfFile:
                self.stop_reason = "the file ends inside a record (truncated)"
                break
            except (McapError, struct.error, ValueError, UnicodeDecodeError, MemoryError) as exc:
                self.stop_reason = f"unreadable record at offset {self.complete_bytes} ({type(exc).__name__})"
                break
            self.complete_bytes = f.tell()
            if isinstance(record, Footer):
                self.footer = True
            if isinstance(record, Chunk) and self._decode:
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as exc:  # any decompression / CRC failure: skip this chunk
                    self.bad_chunks += 1
                    self.bad_chunk_errors.append(f"chunk ending at {self.complete_bytes}: {exc}")
                    continue
                yield from inner
            else:
                yield record


def scan_records(f: IO[bytes], size: int, decode_chunks: bool = True) -> Scan:
    """A Scan of `f`: iterate `scan.records()`, then read where and why it stopped."""
    return Scan(_f=f, _size=size, _decode=decode_chunks)


def _read_message_index(f: IO[bytes], offset: int) -> MessageIndex | None:
    f.seek(offset)
    stream = ReadDataStream(f)
    if stream.read1() != Opcode.MESSAGE_INDEX:
        return None
    stream.read8()
    return MessageIndex.read(stream)


def stats_from_metadata(metadata: dict[str, str]) -> dict[str, Any] | None:
    text = metadata.get("stats_json")
    if not text:
        return None
    try:
        out = json.loads(text)
    except ValueError:
        return None
    return out if isinstance(out, dict) else None


def stats_to_metadata(stats: dict[str, Any], extra: dict[str, str] | None = None) -> dict[str, str]:
    """The recorder's final counters as an MCAP metadata map (str -> str)."""
    md = {k: str(stats[k]) for k in ("received", "recorded", "dropped", "invalid") if k in stats}
    md["stats_json"] = json.dumps(stats, sort_keys=True)
    md.update(extra or {})
    return md


# A rate from fewer messages or a shorter span is noise (2 messages 17 ms apart are not 58 Hz).
MIN_RATE_MESSAGES = 5
MIN_RATE_SPAN_S = 1.0


def inspect_file(path: str | Path, verify: bool = True) -> dict[str, Any]:
    """What `recorder info` prints, as data. RecordingFileError for a bad or unfinished file.
    `verify`: also read every chunk and check its CRC; the damaged ones are in `corrupt_chunks`."""
    p = Path(path)
    f, reader, summary = open_summary(p)
    try:
        stats = summary.statistics
        assert stats is not None
        spans: dict[int, list[int]] = {}
        chunk_messages: dict[int, int] = {}  # chunk start offset -> messages in it
        try:
            for ci in summary.chunk_indexes:
                for cid, offset in ci.message_index_offsets.items():
                    index = _read_message_index(f, offset)
                    if index is None or not index.records:
                        continue
                    chunk_messages[ci.chunk_start_offset] = \
                        chunk_messages.get(ci.chunk_start_offset, 0) + len(index.records)
                    times = [t for t, _ in index.records]
                    lo, hi = min(times), max(times)
                    span = spans.setdefault(cid, [lo, hi])
                    span[0], span[1] = min(span[0], lo), max(span[1], hi)
        except (McapError, EndOfFile, struct.error, ValueError) as exc:
            raise RecordingFileError(f"{p}: corrupt message index ({type(exc).__name__}: {exc}); "
                                     f"`recorder recover` can rebuild it") from None
        channels = []
        for cid, ch in sorted(summary.channels.items(), key=lambda kv: kv[1].topic):
            schema = summary.schemas.get(ch.schema_id)
            count = stats.channel_message_counts.get(cid, 0)
            first, last = spans.get(cid, (None, None))
            span_s = (last - first) / 1e9 if first is not None else 0.0
            rate = (count - 1) / span_s if count >= MIN_RATE_MESSAGES and span_s >= MIN_RATE_SPAN_S else None
            channels.append({
                "topic": ch.topic, "message_encoding": ch.message_encoding,
                "schema": schema.name if schema else "", "schema_encoding": schema.encoding if schema else "",
                "count": count, "first_log_time_ns": first, "last_log_time_ns": last, "rate_hz": rate,
            })
        metadata: dict[str, dict[str, str]] = {}
        for m in reader.iter_metadata():
            metadata[m.name] = dict(m.metadata)
        recorder_stats = stats_from_metadata(metadata.get(STATS_METADATA, {}))
        stats_source = None
        if recorder_stats is not None:
            origin = metadata[STATS_METADATA].get("source")
            stats_source = f"{STATS_METADATA} metadata" + (f", {origin} before the crash" if origin else "")
        if recorder_stats is None and any(c["topic"] == STATS_TOPIC for c in channels):
            for _, _, msg in reader.iter_messages(topics=[STATS_TOPIC], log_time_order=True, reverse=True):
                recorder_stats = json.loads(msg.data)
                stats_source = f"last {STATS_TOPIC} message (the recording was not finished cleanly)"
                break
        corrupt: list[str] = []
        corrupt_messages = 0
        if verify:
            for ci in summary.chunk_indexes:
                try:
                    f.seek(ci.chunk_start_offset + 1 + 8)
                    breakup_chunk(Chunk.read(ReadDataStream(f)), validate_crc=True)
                except Exception as exc:  # report every failure as a corrupt chunk
                    n = chunk_messages.get(ci.chunk_start_offset, 0)
                    corrupt_messages += n
                    t0, t1 = _utc_text(ci.message_start_time), _utc_text(ci.message_end_time)
                    corrupt.append(f"chunk at offset {ci.chunk_start_offset} ({n} messages, {t0} .. {t1}): "
                                   f"{type(exc).__name__}: {exc}")
        hands = _hands(reader, channels)
        header = reader.get_header()
        start, end = stats.message_start_time, stats.message_end_time
        return {
            "path": str(p), "file_bytes": p.stat().st_size, "library": header.library,
            "profile": header.profile, "messages": stats.message_count, "channels": channels,
            "chunks": stats.chunk_count, "schemas": stats.schema_count, "metadata": metadata,
            "start_ns": start if stats.message_count else None,
            "end_ns": end if stats.message_count else None,
            "duration_s": (end - start) / 1e9 if stats.message_count else 0.0,
            "recorder_stats": recorder_stats, "recorder_stats_source": stats_source,
            "recovered": RECOVERY_METADATA in metadata, "verified": verify, "corrupt_chunks": corrupt,
            "corrupt_messages": corrupt_messages, "hands": hands,
        }
    finally:
        f.close()


def _hands(reader: SeekingReader, channels: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The hands of a recording, from its raw per-hand channels (docs/protocol.md, "Hands"):
    one entry per key hand (the bare key first, then each `/<hand_id>` chunk) with the
    hand_id and side its first pose or reference message says, and its streams' counts."""
    from common.keys import HAND_KINDS, KeyKind, parse_key
    from common.messages import decode

    by_hand: dict[str | None, dict[str, Any]] = {}
    for c in channels:
        if c["message_encoding"] != MSGPACK:
            continue
        try:
            parsed = parse_key(c["topic"])
        except ValueError:
            continue
        if parsed.kind not in HAND_KINDS:
            continue
        hand = by_hand.setdefault(parsed.hand_id, {"key_hand_id": parsed.hand_id, "hand_id": None,
                                                   "side": None, "streams": {}})
        hand["streams"][parsed.kind.value] = hand["streams"].get(parsed.kind.value, 0) + c["count"]
        if parsed.kind in (KeyKind.FUSION_POSE, KeyKind.REFERENCE_POSE) and hand["side"] is None:
            try:
                for _, _, message in reader.iter_messages(topics=[c["topic"]]):
                    msg = decode(message.data)
                    hand["hand_id"] = hand["hand_id"] or getattr(msg, "hand_id", None)
                    hand["side"] = getattr(msg, "side", None)
                    break
            except Exception:  # not a message, or a corrupt chunk (zstd, CRC): `verify` reports that
                pass
    return [by_hand[k] for k in sorted(by_hand, key=lambda k: (k is not None, k or ""))]


def _utc_text(t_ns: int) -> str:
    import datetime as _dt

    return _dt.datetime.fromtimestamp(t_ns / 1e9, tz=_dt.UTC).strftime("%H:%M:%S.%f")[:-3]


def iter_indexed_messages(reader: SeekingReader, topics: list[str]) -> Iterator[tuple[Channel, Message]]:
    """Messages of `topics` in log-time order (a finished file)."""
    for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
        yield channel, message


# --- recover --------------------------------------------------------------------------------------


def recover_file(src: str | Path, dst: str | Path, overwrite: bool = False,
                 chunk_size: int = 1 << 20, compression: str = "zstd") -> dict[str, Any]:
    """Rewrite every complete message of `src` (finished or not) into a new indexed file `dst`.

    Reads record by record and stops at the first incomplete one (a truncated tail);
    complete chunks whose CRC fails are skipped and counted. Schemas, channels (with their
    metadata), metadata and attachments are kept; messages keep their times and sequence.
    """
    src_p, dst_p = Path(src), Path(dst)
    f, size = _open_mcap(src_p)
    try:
        if dst_p.exists() and dst_p.resolve() == src_p.resolve():
            raise RecordingFileError(f"{dst_p}: the output must not be the input", 2)
        scan = scan_records(f, size)
        sink = McapSink(dst_p, chunk_size=chunk_size, compression=compression, overwrite=overwrite,
                        flush_interval_s=float("inf"), fsync=True)
        schema_ids: dict[int, tuple[int, str]] = {}
        channel_ids: dict[int, int] = {}
        orphans = 0
        messages = 0
        metadata_records = 0
        header: Header | None = None
        last_stats: dict[str, Any] | None = None
        stats_channel: int | None = None
        metadata_names: set[str] = set()
        data_end = False
        try:
            for record in scan.records():
                if isinstance(record, Header):
                    header = record
                elif isinstance(record, DataEnd):
                    data_end = True  # the summary repeats schemas and channels: nothing new after this
                elif data_end:
                    continue
                elif isinstance(record, Schema):
                    if record.id not in schema_ids:
                        sid = sink.register_schema(record.name, record.encoding, record.data)
                        schema_ids[record.id] = (sid, record.name)
                elif isinstance(record, Channel):
                    if record.id in channel_ids:
                        continue
                    if record.schema_id != 0 and record.schema_id not in schema_ids:
                        log.warning("recover: channel %s refers to a lost schema %d; skipped", record.topic,
                                    record.schema_id)
                        continue
                    sid, sname = schema_ids.get(record.schema_id, (0, ""))
                    channel_ids[record.id] = sink.register_channel(record.topic, record.message_encoding, sid,
                                                                   sname, dict(record.metadata))
                    if record.topic == STATS_TOPIC:
                        stats_channel = record.id
                elif isinstance(record, Message):
                    cid = channel_ids.get(record.channel_id)
                    if cid is None:
                        orphans += 1
                        continue
                    sink.write(cid, record.data, record.log_time, record.publish_time, record.sequence)
                    messages += 1
                    if record.channel_id == stats_channel:
                        with contextlib.suppress(ValueError):
                            last_stats = json.loads(record.data)
                elif isinstance(record, Metadata):
                    sink.add_metadata(record.name, dict(record.metadata))
                    metadata_names.add(record.name)
                    metadata_records += 1
                elif isinstance(record, Attachment):
                    sink._writer.add_attachment(record.create_time, record.log_time, record.name,
                                                record.media_type, record.data)
            lost_bytes = size - scan.complete_bytes if not scan.footer else 0
            report = {
                "source": str(src_p), "output": str(dst_p), "messages": messages,
                "channels": len(channel_ids), "schemas": len(schema_ids), "metadata": metadata_records,
                "bad_chunks": scan.bad_chunks,
                "orphan_messages": orphans, "complete_bytes": scan.complete_bytes, "source_bytes": size,
                "discarded_tail_bytes": lost_bytes, "source_finished": scan.footer,
                "stop_reason": scan.stop_reason, "source_library": header.library if header else None,
            }
            sink.add_metadata(RECOVERY_METADATA, {k: "" if v is None else str(v) for k, v in report.items()})
            if STATS_METADATA not in metadata_names and last_stats is not None:
                sink.add_metadata(STATS_METADATA, stats_to_metadata(
                    last_stats, {"clean_shutdown": "false", "source": f"last {STATS_TOPIC} message"}))
        finally:
            sink.close()
        return report
    finally:
        f.close()


def read_all_messages(path: str | Path) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Every message of a finished file in log-time order (for tools and tests); a corrupt
    chunk raises CorruptChunkError."""
    f, reader, _summary = open_summary(path, validate_crcs=True)
    try:
        yield from checked_messages(path, reader.iter_messages(log_time_order=True))
    finally:
        f.close()


__all__ = [
    "JSON", "JSONSCHEMA", "MSGPACK", "PROTOBUF", "STATS_METADATA", "STATS_TOPIC", "CorruptChunkError",
    "McapSink", "checked_messages", "corrupt_chunk_advice",
    "RecordingFileError", "inspect_file", "open_summary", "read_all_messages", "recover_file",
    "reference_poses", "scan_records", "stats_to_metadata",
]


def reference_poses(path: str | Path):
    """(N, 26) ndarray: the poses of a recording's raw `handtrack/<rig>/reference/pose` stream."""
    import numpy as np

    from common.messages import decode

    poses = [decode(msg.data).pose for _schema, channel, msg in read_all_messages(path)
             if channel.message_encoding == MSGPACK and channel.topic.endswith("/reference/pose")]
    if not poses:
        raise ValueError(f"{path}: no reference pose stream (handtrack/<rig>/reference/pose)")
    return np.stack(poses)
