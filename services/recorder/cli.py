"""`recorder`: record a rig's Zenoh streams to MCAP, replay, inspect and repair recordings.

    recorder --out capture.mcap                 record handtrack/<rig>/** until Ctrl-C / SIGTERM
    recorder replay capture.mcap --rate 2       publish the raw streams again at 2x speed
    recorder info capture.mcap                  topics, counts, duration, rates, recorder drops
    recorder recover killed.mcap fixed.mcap     rewrite what a killed recording holds, indexed

Exit codes: 0 success; 1 a bad recording (corrupt, truncated, not MCAP) or a failed
recording (I/O error); 2 a usage error (bad option, missing file, output exists, Zenoh
configuration error).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import textwrap
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from common.config import ConfigError
from common.transport import TransportError, add_zenoh_args, open_session, zenoh_config_from_args
from services.cli import ArgumentParser, console_main, non_negative_float, positive_float, positive_int
from services.lifecycle import stop_on_signals
from services.recorder.mcapio import (
    COMPRESSIONS,
    RecordingFileError,
    corrupt_chunk_advice,
    inspect_file,
    recover_file,
)
from services.recorder.recorder import Recorder, RecorderConfig, summary_line
from services.recorder.replay import ReplayOptions, replay
from services.recorder.view import HAND_HELP, HandModels

log = logging.getLogger("recorder")

SUBCOMMANDS = ("record", "replay", "info", "recover")
EXIT_OK, EXIT_BAD_FILE, EXIT_USAGE = 0, 1, 2

_RECORD_DESCRIPTION = """\
Record every stream of one rig (handtrack/<rig>/**) into an MCAP file, viewable in Foxglove.

Each valid message is written twice: raw, exactly the msgpack bytes received (message
encoding `msgpack`, topic = the Zenoh key, for `recorder replay` and re-processing), and as
a Foxglove view (protobuf foxglove.* schemas and JSON channels with a JSON schema:
/<cam>/image, /<cam>/annotations, /<cam>/calibration, /hand/skeleton, /tf, /hand/joints,
/hand/errors, /fusion/status, ...; a further hand's topics end in /<hand_id>). Samples
that are not valid handtrack messages are not written; they are counted as `invalid` (by
key and reason). Zenoh callbacks only enqueue:
when the write queue is full (a disk too slow) samples are dropped and counted by key.
The counters are logged on exit and stored in the file (/recorder/stats about once a
second, and a handtrack.recorder metadata record), so `recorder info` shows them.

Crash safety: chunks close at least every --flush-interval-s and the file is then flushed
and fsync'ed; SIGINT / SIGTERM finish the file (summary and index; a second Ctrl-C stops
without writing what is still queued, counting it as dropped); after a SIGKILL at most
about the last second is lost and `recorder recover` makes the rest readable again.
"""

_EPILOG = """\
other commands (each has --help):
  recorder replay FILE [--rate R | --fast] [--loop] [--topics KEYEXPR ...] [--include-fusion]
  recorder info FILE [--json] [--no-verify]
  recorder recover IN OUT

exit codes: 0 success; 1 bad or unfinished recording, or recording failed (I/O error);
2 usage error (bad option, missing file, output exists, Zenoh configuration error)
"""


def _wrap(text: str) -> str:
    return textwrap.fill(text, 90)


_non_negative_float = non_negative_float
_positive_int = positive_int


def _flush_interval(value: str) -> float:
    x = positive_float(value)
    if x > 1.0:
        raise argparse.ArgumentTypeError(f"expected at most 1 s (crash safety), got {value!r}")
    return x


def _log_level_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                   type=str.upper, help="log verbosity (INFO)")


def build_record_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="recorder", usage="recorder [record] --out FILE [options]",
                                description=_RECORD_DESCRIPTION, epilog=_EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-o", "--out", type=Path, required=True, metavar="FILE", help="MCAP file to write")
    p.add_argument("--overwrite", action="store_true", help="replace FILE if it exists (default: refuse)")
    p.add_argument("--duration-s", type=_non_negative_float, default=0.0, metavar="S",
                   help="stop after S seconds (default 0: until SIGINT / SIGTERM)")
    g = p.add_argument_group("file")
    g.add_argument("--chunk-size-kib", type=_positive_int, default=1024, metavar="KIB",
                   help="close a chunk once it holds this much (1024 KiB)")
    g.add_argument("--flush-interval-s", type=_flush_interval, default=0.5, metavar="S",
                   help="close the open chunk, flush and fsync at least this often, at most 1 s (0.5): "
                        "what a SIGKILL or power cut can lose")
    g.add_argument("--compression", choices=sorted(COMPRESSIONS), default="zstd",
                   help="chunk compression (zstd)")
    g.add_argument("--no-fsync", action="store_true",
                   help="flush to the OS but do not fsync (a SIGKILL still loses at most one flush interval; "
                        "a power cut may lose more)")
    g.add_argument("--queue-size", type=_positive_int, default=4096, metavar="N",
                   help="write queue bound in messages (4096, ~15 s of four cameras); beyond it samples are "
                        "dropped and counted")
    g.add_argument("--queue-mb", type=_positive_int, default=512, metavar="MB",
                   help="write queue bound in MB of payload (512)")
    v = p.add_argument_group("Foxglove view")
    v.add_argument("--raw-only", action="store_true",
                   help="write only the raw msgpack streams (no Foxglove view; least CPU)")
    v.add_argument("--hand", action="append", default=None, metavar="FILE",
                   help=HAND_HELP)
    v.add_argument("--annotation-hold-ms", type=_non_negative_float, default=500.0, metavar="MS",
                   help="a frame's annotations wait up to this long for the fused pose of its capture time "
                        "(500)")
    v.add_argument("--match-tolerance-ms", type=_non_negative_float, default=1.0, metavar="MS",
                   help="fused and reference poses (and poses and frames) whose t_capture_ns differ by at "
                        "most this are the same instant (1.0)")
    _log_level_arg(p)
    add_zenoh_args(p)
    return p


def build_replay_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="recorder replay", formatter_class=argparse.RawDescriptionHelpFormatter,
        description=_wrap("Publish the raw streams of a recording (its msgpack channels) to their original "
                    "Zenoh keys, in recorded order, with the recorded timing divided by --rate, so a fusion "
                    "service can re-process it; every hand's keys of a multi-hand rig as recorded "
                    "(reference/pose/<hand_id>, ...). Fusion's and gesture-service's outputs (fusion/pose "
                    "and fusion/pose/<hand_id>, fusion/status, gesture/...) are not replayed unless "
                    "--include-fusion. Prints progress on stderr."),
        epilog="--rig-name NAME republishes under handtrack/NAME/... instead of the recorded rig. "
               "Default: the recorded keys' rig; if nothing subscribes to it but a subscriber of rig "
               "'default' exists (a fusion-service started without --rig-name), that rig, said in one "
               "line.\n\n" + _EPILOG.split("\n\n", 1)[1])
    p.add_argument("file", type=Path, metavar="FILE",
                   help="a finished MCAP recording (see `recorder recover`)")
    p.add_argument("--rate", type=_non_negative_float, default=1.0, metavar="R",
                   help="speed factor: 2 = twice as fast, 0 = as fast as possible (1)")
    p.add_argument("--fast", action="store_true", help="as fast as possible (same as --rate 0)")
    p.add_argument("--loop", action="store_true", help="start over at the end, until SIGINT / SIGTERM")
    p.add_argument("--topics", nargs="+", default=[], metavar="KEYEXPR",
                   help="replay only raw streams matching these Zenoh key expressions, "
                        "e.g. 'handtrack/*/cam/*/features' (default: all)")
    p.add_argument("--include-fusion", action="store_true",
                   help="also replay fusion/pose (every hand's), fusion/status and gesture-service's "
                        "gesture/... (default: left out, so a running fusion re-processes the recording)")
    p.add_argument("--congestion", choices=["block", "drop"], default="block",
                   help="Zenoh congestion control of the replay publishers: block (default; slow down rather "
                        "than lose samples) or drop (as live cameras do)")
    p.add_argument("--wait-s", type=_non_negative_float, default=3.0, metavar="S",
                   help="wait up to S seconds for a matching subscriber before starting (3)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _log_level_arg(p)
    add_zenoh_args(p)
    p.set_defaults(rig_name=None)
    return p


def build_info_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="recorder info", formatter_class=argparse.RawDescriptionHelpFormatter,
        description=_wrap("Summarise a recording: every topic with its encoding, schema, message count and "
                    "rate (- for fewer than 5 messages or under 1 s); duration; the hands (each per-hand key "
                    "with the hand_id and side its messages say); and the recorder's own "
                    "counters (received, recorded, dropped because "
                    "the write queue was full, invalid samples, seq gaps). An unfinished (killed) or corrupt "
                    "file is an error (exit 1) that says how to recover it."),
        epilog=_EPILOG.split("\n\n", 1)[1])
    p.add_argument("file", type=Path, metavar="FILE")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--no-verify", dest="verify", action="store_false",
                   help="read only the summary and index; do not read every chunk and check its CRC "
                        "(by default info reads the whole file, so a corrupt chunk is an error, exit 1)")
    p.add_argument("--verify", dest="verify", action="store_true", default=True,
                   help="check every chunk's CRC (the default; kept for scripts)")
    _log_level_arg(p)
    return p


def build_recover_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="recorder recover", formatter_class=argparse.RawDescriptionHelpFormatter,
        description=_wrap("Rewrite every complete record of IN (typically a recording whose recorder was "
                    "killed, so the file has no summary or index and ends inside a record) into a new, "
                    "indexed OUT. "
                    "Reading stops at the first incomplete record; complete chunks that fail their CRC are "
                    "skipped and counted. Channels, schemas, metadata and message times are kept; the last "
                    "/recorder/stats message becomes OUT's recorder counters."),
        epilog=_EPILOG.split("\n\n", 1)[1])
    p.add_argument("input", type=Path, metavar="IN")
    p.add_argument("output", type=Path, metavar="OUT")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.add_argument("--compression", choices=sorted(COMPRESSIONS), default="zstd", help="(zstd)")
    p.add_argument("--chunk-size-kib", type=_positive_int, default=1024, metavar="KIB", help="(1024)")
    _log_level_arg(p)
    return p


PARSERS = {"record": build_record_parser, "replay": build_replay_parser, "info": build_info_parser,
           "recover": build_recover_parser}


def _error(cmd: str, text: str) -> None:
    print(f"recorder{' ' + cmd if cmd else ''}: error: {text}", file=sys.stderr)


def cmd_record(args: argparse.Namespace) -> int:
    try:
        zconf = zenoh_config_from_args(args)
        hand = None if args.raw_only else HandModels.load(args.hand)
    except (ConfigError, ValueError, OSError) as exc:
        _error("record", str(exc))
        return EXIT_USAGE
    config = RecorderConfig(
        out=args.out, rig=args.rig_name, chunk_size=args.chunk_size_kib * 1024, compression=args.compression,
        flush_interval_s=args.flush_interval_s, queue_size=args.queue_size, queue_bytes=args.queue_mb << 20,
        annotation_hold_s=args.annotation_hold_ms / 1e3, match_tolerance_s=args.match_tolerance_ms / 1e3,
        raw_only=args.raw_only, overwrite=args.overwrite, fsync=not args.no_fsync)
    if config.out.exists() and not config.overwrite:  # before the session: a usage error at once
        _error("record", f"{config.out}: already exists (use --overwrite to replace it)")
        return EXIT_USAGE
    stop = threading.Event()
    recorder: Recorder | None = None

    def on_signal(signum, _frame):  # (not lifecycle.stop_on_signals: a second signal aborts the drain)
        if stop.is_set() and recorder is not None:
            log.warning("signal %d again: stopping without writing what is still queued", signum)
            recorder.abort()
        else:
            log.info("signal %d: finishing %s", signum, config.out)
            stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        # The session first, then the file: a session that fails to open leaves no file behind.
        with open_session(zconf) as session:
            recorder = Recorder(config, hand)
            recorder.start(session)
            log.info("recording %s to %s", recorder.key_expr, config.out)
            deadline = time.monotonic() + args.duration_s if args.duration_s > 0 else None
            while not stop.wait(0.1):
                if recorder.failed is not None or not recorder.running:
                    break
                if deadline is not None and time.monotonic() >= deadline:
                    break
            stats = recorder.stop()
    except RecordingFileError as exc:
        _error("record", str(exc))
        return exc.exit_code
    except TransportError as exc:
        if recorder is not None:
            recorder.stop()
        _error("record", str(exc))
        return EXIT_USAGE
    line = summary_line(stats, config.out)
    if recorder.failed is not None:
        _error("record", f"recording failed: {type(recorder.failed).__name__}: {recorder.failed}; {line}")
        return EXIT_BAD_FILE
    (log.warning if stats["dropped"] or stats["invalid"] else log.info)("%s", line)
    return EXIT_OK


def cmd_replay(args: argparse.Namespace) -> int:
    try:
        zconf = zenoh_config_from_args(args)
    except ConfigError as exc:
        _error("replay", str(exc))
        return EXIT_USAGE
    opts = ReplayOptions(rate=0.0 if args.fast else args.rate, loop=args.loop, topics=tuple(args.topics),
                         include_fusion=args.include_fusion, as_rig=args.rig_name, congestion=args.congestion,
                         wait_s=args.wait_s, progress=not args.no_progress)
    stop = threading.Event()
    stop_on_signals(stop, log)
    try:
        with open_session(zconf) as session:
            sent = replay(args.file, session, opts, stop)
    except RecordingFileError as exc:
        _error("replay", str(exc))
        return exc.exit_code
    except TransportError as exc:
        _error("replay", str(exc))
        return EXIT_USAGE
    log.info("replayed %d messages from %s%s", sent, args.file, " (interrupted)" if stop.is_set() else "")
    return EXIT_OK


def _utc(t_ns: int | None) -> str:
    if t_ns is None:
        return "-"
    return datetime.fromtimestamp(t_ns / 1e9, tz=UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + "Z"


def format_info(info: dict[str, Any]) -> str:
    mb = info["file_bytes"] / 1e6
    lines = [f"{info['path']}: {mb:.2f} MB, finished MCAP with summary and index ({info['library']})"]
    if info["recovered"]:
        rec = info["metadata"].get("handtrack.recovery", {})
        lines.append(f"  recovered by `recorder recover` from {rec.get('source', '?')}: "
                     f"{rec.get('discarded_tail_bytes', '?')} incomplete tail bytes discarded, "
                     f"{rec.get('bad_chunks', '?')} corrupt chunks skipped")
    lines.append(f"  {info['messages']} messages in {len(info['channels'])} channels, "
                 f"{info['chunks']} chunks; duration {info['duration_s']:.3f} s, "
                 f"{_utc(info['start_ns'])} .. {_utc(info['end_ns'])}")
    width = max([len(c["topic"]) for c in info["channels"]] + [5])
    lines.append("")
    lines.append(f"  {'topic':<{width}}  {'encoding':<9} {'schema':<30} {'messages':>9} {'rate Hz':>8}")
    for c in info["channels"]:
        rate = "-" if c["rate_hz"] is None else f"{c['rate_hz']:.2f}"
        lines.append(f"  {c['topic']:<{width}}  {c['message_encoding']:<9} {c['schema']:<30} "
                     f"{c['count']:>9} {rate:>8}")
    if info.get("hands"):
        lines.append("")
        lines.append(f"  hands: {len(info['hands'])}")
        for h in info["hands"]:
            key = "bare key (first hand)" if h["key_hand_id"] is None else f"key .../{h['key_hand_id']}"
            said = ", ".join(f"{f} {h[f]}" for f in ("hand_id", "side") if h[f] is not None) or \
                "no hand_id / side (a one-hand producer)"
            streams = ", ".join(f"{k} {n}" for k, n in sorted(h["streams"].items()))
            lines.append(f"    {key}: {said}; {streams}")
    stats = info["recorder_stats"]
    lines.append("")
    if stats is None:
        lines.append("  recorder counters: none in this file (not written by handtrack's recorder?)")
    else:
        lines.append(f"  recorder: received {stats.get('received', 0)}, recorded {stats.get('recorded', 0)}, "
                     f"dropped {stats.get('dropped', 0)} (write queue full), "
                     f"invalid {stats.get('invalid', 0)} (not handtrack messages)  "
                     f"[as of {_utc(stats.get('t_ns'))}, from the {info['recorder_stats_source']}]")
        for key, title in (("dropped_by_topic", "dropped"), ("invalid_by_topic", "invalid"),
                           ("invalid_by_reason", "invalid by reason"),
                           ("seq_gaps_by_topic", "seq gaps (lost before reaching the recorder)")):
            for topic, n in (stats.get(key) or {}).items():
                lines.append(f"    {title}: {topic}: {n}")
    if info["verified"]:
        if info["corrupt_chunks"]:
            lines.append(f"  verify: {len(info['corrupt_chunks'])} corrupt chunks:")
            lines.extend(f"    {c}" for c in info["corrupt_chunks"])
        else:
            lines.append("  verify: every chunk reads back and matches its CRC")
    return "\n".join(lines)


def cmd_info(args: argparse.Namespace) -> int:
    try:
        info = inspect_file(args.file, verify=args.verify)
    except RecordingFileError as exc:
        _error("info", str(exc))
        return exc.exit_code
    print(json.dumps(info, indent=2, sort_keys=True) if args.json else format_info(info))
    if info["corrupt_chunks"]:
        sys.stdout.flush()
        _error("info", f"{args.file}: {len(info['corrupt_chunks'])} of {info['chunks']} chunks are corrupt "
                       f"({info['corrupt_messages']} messages unreadable; listed above); "
                       f"{corrupt_chunk_advice(args.file)}")
        return EXIT_BAD_FILE
    return EXIT_OK


def cmd_recover(args: argparse.Namespace) -> int:
    try:
        report = recover_file(args.input, args.output, overwrite=args.overwrite, compression=args.compression,
                              chunk_size=args.chunk_size_kib * 1024)
    except RecordingFileError as exc:
        _error("recover", str(exc))
        return exc.exit_code
    tail = "" if report["source_finished"] else \
        f"; discarded {report['discarded_tail_bytes']} bytes at the end ({report['stop_reason']})"
    print(f"recovered {report['messages']} messages in {report['channels']} channels from {report['source']} "
          f"into {report['output']}{tail}; {report['bad_chunks']} corrupt chunks skipped, "
          f"{report['orphan_messages']} messages of lost channels skipped")
    if report["messages"] == 0:
        log.warning("%s held no complete message", args.input)
    return EXIT_OK


COMMANDS = {"record": cmd_record, "replay": cmd_replay, "info": cmd_info, "recover": cmd_recover}


# `recorder export-video` lives in its own module (services/recorder/export.py).
from services.recorder import export as _export  # noqa: E402

SUBCOMMANDS += ("export-video",)
PARSERS["export-video"] = _export.build_parser
COMMANDS["export-video"] = _export.cmd_export_video


@console_main("recorder")
def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    cmd = "record"
    if argv and argv[0] in SUBCOMMANDS:
        cmd = argv.pop(0)
    elif argv and not argv[0].startswith("-"):  # `record` takes no positional argument
        _error("", f"unknown command {argv[0]!r}; choose from {', '.join(SUBCOMMANDS)} "
                   f"(or none, to record: recorder --out FILE)")
        return EXIT_USAGE
    args = PARSERS[cmd]().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return COMMANDS[cmd](args)


if __name__ == "__main__":
    raise SystemExit(main())
