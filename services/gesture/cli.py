"""`handtrack-gesture`: record demonstrations of a gesture and build the gesture set file.

    handtrack-gesture record swipe_twice --count 5 --out demos/   # live: perform it 5 times
    handtrack-gesture record pinch_drag --recording s.mcap --labels labels.csv --out demos/
    handtrack-gesture record check --sim --count 5 --out demos/   # from the simulated glove
    handtrack-gesture train demos/*.npz --out gestures.json       # the shipped set + yours
    gesture-service --gestures gestures.json

`record` cuts the pose stream into movements exactly as gesture-service does (a movement
starts when the hand or its fingers move and ends after 100 ms of rest) and keeps each one
as a demonstration: live, each movement while it runs (hold still between repetitions); from
a recording, the movement that overlaps each labelled range most (labels CSV: `name,t_start,
t_end`, seconds from the recording's first pose, or integer ns since the epoch). It writes
`<out>/<name>.npz`. `train` builds a gesture set from such files: up to 5 templates per
gesture (the medoid, then farthest-first) and a distance threshold from their spread; by
default on top of the shipped set (`--no-base` for yours alone).
"""

from __future__ import annotations

import argparse
import csv
import logging
import sys
import threading
import time
from pathlib import Path

import numpy as np

from common import keys
from common.config import ConfigError
from common.hand_model import load_hand_model
from common.keys import check_id
from common.messages import MessageError, MsgType, TrackStatus, decode
from services.cli import ArgumentParser, UsageError, console_main, positive_float, positive_int
from services.gesture.recogniser import (
    N_FEATURES,
    GestureSet,
    RecogniserConfig,
    build_gesture_set,
    segments_of,
)
from services.gesture.service import default_gesture_set_path

log = logging.getLogger("handtrack-gesture")


def save_demos(out_dir: Path, name: str, feats: list[np.ndarray], source: str) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}.npz"
    np.savez_compressed(path, name=name, features=np.stack(feats), source=source)
    return path


def load_demos(path: Path) -> tuple[str, np.ndarray]:
    try:
        z = np.load(path, allow_pickle=False)
        name, feats = str(z["name"]), np.asarray(z["features"], float)
    except (OSError, KeyError, ValueError) as exc:
        raise UsageError(f"{path}: not a demonstrations file of `handtrack-gesture record` ({exc})") from None
    if feats.ndim != 3 or feats.shape[2] != N_FEATURES or len(feats) == 0:
        raise UsageError(f"{path}: features must be (n >= 1, samples, {N_FEATURES}), got {feats.shape}")
    return name, feats


def _record_sim(args, hand, config) -> tuple[list[np.ndarray], str]:
    from services.eval.gesture_eval import demos_from_scripts
    from sim.gestures import NOMINAL, SEED_RANGES, GestureScript

    if args.name not in NOMINAL:
        raise UsageError(f"--sim: no scripted gesture {args.name!r}; scripted: {', '.join(NOMINAL)}")
    seed0 = SEED_RANGES["train"].start + args.seed
    scripts = [GestureScript(hand, seed0 + i, (args.name,), n_instances=1) for i in range(args.count)]
    feats = demos_from_scripts(hand, scripts, config).get(args.name, [])
    source = f"sim/gestures.py {args.name}, training seeds {seed0}..{seed0 + args.count - 1}"
    return feats[: args.count], source


def _read_labels(path: Path, t0_ns: int) -> list[tuple[str, int, int]]:
    out = []
    try:
        with path.open(newline="") as f:
            for i, row in enumerate(csv.reader(f), 1):
                if not row or row[0].startswith("#") or row[0].strip() == "name":
                    continue
                if len(row) != 3:
                    raise UsageError(f"{path}:{i}: expected name,t_start,t_end")
                name = row[0].strip()
                if "." in row[1] + row[2]:
                    a, b = float(row[1]), float(row[2])
                else:
                    a, b = int(row[1]), int(row[2])
                if isinstance(a, float) or a < 10**15:  # seconds from the first pose
                    a, b = t0_ns + int(float(a) * 1e9), t0_ns + int(float(b) * 1e9)
                if b <= a:
                    raise UsageError(f"{path}:{i}: t_end must be after t_start")
                out.append((name, int(a), int(b)))
    except OSError as exc:
        raise UsageError(f"--labels: {exc}") from None
    except ValueError as exc:
        raise UsageError(f"--labels {path}: {exc}") from None
    return out


def _record_file(args, hand, config) -> tuple[list[np.ndarray], str]:
    from services.recorder.mcapio import MSGPACK, RecordingFileError, read_all_messages

    if args.labels is None:
        raise UsageError("--recording needs --labels (a CSV of name,t_start,t_end)")
    t, poses = [], []
    try:
        for _s, channel, msg in read_all_messages(args.recording):
            if channel.message_encoding == MSGPACK and channel.topic.endswith("/fusion/pose"):
                try:
                    m = decode(msg.data, MsgType.POSE)
                except MessageError:
                    continue
                if m.status != TrackStatus.LOST:
                    t.append(m.t_capture_ns)
                    poses.append(m.to_pose_vector())
    except RecordingFileError as exc:
        raise UsageError(str(exc)) from None
    if not t:
        raise UsageError(f"{args.recording}: no fusion pose stream")
    order = np.argsort(t)
    t_ns, P = np.array(t, dtype=np.int64)[order], np.stack(poses)[order]
    labels = [lab for lab in _read_labels(args.labels, int(t_ns[0])) if lab[0] == args.name]
    if not labels:
        raise UsageError(f"--labels {args.labels}: no range labelled {args.name!r}")
    segs = segments_of(hand, t_ns, P, config)
    feats = []
    for _name, a, b in labels:
        ov = [min(b, s1) - max(a, s0) for s0, s1, _ in segs]
        if ov and max(ov) > 0:
            feats.append(segs[int(np.argmax(ov))][2])
        else:
            print(f"handtrack-gesture: warning: no movement in the labelled range {a}..{b} ns",
                  file=sys.stderr)
    return feats, f"{args.recording} with {args.labels}"


def _record_live(args, hand, config) -> tuple[list[np.ndarray], str]:
    from common.transport import DropCounter, open_session, subscribe_messages, zenoh_config_from_args
    from services.gesture.recogniser import Recogniser

    zconf = zenoh_config_from_args(args)
    feats: list[np.ndarray] = []
    done = threading.Event()
    rec = Recogniser(hand, None, config)
    lock = threading.Lock()
    orig = rec._finish

    def finish(t_detect_ns):
        seg = rec._segment
        n_trim = max(config.rest_frames - 1, 0)
        trimmed = seg[: len(seg) - n_trim] if len(seg) > config.rest_frames + 2 else seg
        dur = (trimmed[-1][0] - trimmed[0][0]) / 1e9
        if dur >= config.min_segment_s and len(feats) < args.count:
            feats.append(rec.last_segment_features(trimmed))
            print(f"demonstration {len(feats)}/{args.count} of {args.name}: {dur:.2f} s", flush=True)
            if len(feats) >= args.count:
                done.set()
        return orig(t_detect_ns)

    rec._finish = finish  # type: ignore[method-assign]

    def on_pose(_key, msg):
        with lock:
            rec.step(msg.t_capture_ns, msg.to_pose_vector(), msg.status != TrackStatus.LOST)

    print(f"perform {args.name} {args.count} times, holding still for a moment between repetitions",
          flush=True)
    with open_session(zconf) as session:
        sub = subscribe_messages(session, keys.fusion_pose(args.rig_name), on_pose, DropCounter(), log,
                                 MsgType.POSE)
        ok = done.wait(args.timeout_s)
        sub.undeclare()
    if not ok and not feats:
        raise UsageError(f"no movement seen on {keys.fusion_pose(args.rig_name)} within {args.timeout_s:g} s")
    return feats, f"live rig {args.rig_name} at {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}"


def _cmd_record(args) -> int:
    try:
        check_id("gesture name", args.name)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    hand = load_hand_model(args.hand)
    config = RecogniserConfig()
    if args.sim:
        feats, source = _record_sim(args, hand, config)
    elif args.recording is not None:
        feats, source = _record_file(args, hand, config)
    else:
        feats, source = _record_live(args, hand, config)
    if not feats:
        raise UsageError(f"no demonstration of {args.name} recorded")
    path = save_demos(args.out, args.name, feats, source)
    print(f"wrote {path}: {len(feats)} demonstrations of {args.name}")
    return 0


def _cmd_train(args) -> int:
    if args.out.exists() and not args.force:
        raise UsageError(f"--out {args.out} exists (--force replaces it)")
    config = RecogniserConfig()
    base = None
    if not args.no_base:
        base = GestureSet.load(args.base or default_gesture_set_path())
    demos: dict[str, list[np.ndarray]] = {}
    for path in args.demos:
        name, feats = load_demos(path)
        if feats.shape[1] != config.n_samples:
            raise UsageError(f"{path}: {feats.shape[1]} samples per demonstration, "
                             f"expected {config.n_samples}")
        demos.setdefault(name, []).extend(list(feats))
    if args.sim_builtin:
        from services.eval.gesture_eval import TRAIN_SEED0, demos_from_scripts
        from sim.gestures import BUILTIN_KINDS, GestureScript

        hand = load_hand_model(args.hand)
        scripts = [GestureScript(hand, TRAIN_SEED0 + i, BUILTIN_KINDS, n_instances=len(BUILTIN_KINDS) + 1)
                   for i in range(8)]
        for name, feats in demos_from_scripts(hand, scripts, config).items():
            demos.setdefault(name, []).extend(feats)
    if not demos and base is None:
        raise UsageError("nothing to train: give demonstration files (or --sim-builtin)")
    built = build_gesture_set(demos, config, source=", ".join(str(p) for p in args.demos) or "sim built-in")
    out = base if base is not None else GestureSet(config=built.config)
    for name in built.names:
        if base is not None and name in base.templates:
            print(f"{name}: replaces the base set's templates")
        out.templates[name], out.thresholds[name] = built.templates[name], built.thresholds[name]
    out.source = "; ".join(s for s in (out.source, built.source) if s)
    out.save(args.out)
    print(f"wrote {args.out}: {len(out.names)} gestures ({', '.join(out.names)})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from common.transport import add_zenoh_args

    p = ArgumentParser(prog="handtrack-gesture", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("record", help="record demonstrations of one gesture (live, a recording, or sim)")
    r.add_argument("name", help="the gesture's name (an id: letters, digits, _ - .)")
    r.add_argument("--out", type=Path, default=Path("demos"), help="directory for <name>.npz (./demos)")
    r.add_argument("--count", type=positive_int, default=5, help="demonstrations to record (5)")
    r.add_argument("--timeout-s", type=positive_float, default=120.0, help="live: give up after this (120 s)")
    r.add_argument("--recording", type=Path, default=None, help="an MCAP with a fusion pose stream")
    r.add_argument("--labels", type=Path, default=None, help="with --recording: CSV name,t_start,t_end")
    r.add_argument("--sim", action="store_true", help="from the simulated glove's scripted gesture NAME")
    r.add_argument("--seed", type=positive_int, default=500, help="--sim: first training seed offset (500)")
    r.add_argument("--hand", type=Path, default=None, help="hand-model file")
    add_zenoh_args(r)
    r.set_defaults(func=_cmd_record)
    t = sub.add_parser("train", help="build a gesture set file from demonstrations")
    t.add_argument("demos", type=Path, nargs="*", help="files written by `record`")
    t.add_argument("--out", type=Path, required=True,
                   help="gesture set JSON to write (gesture-service --gestures)")
    t.add_argument("--base", type=Path, default=None, help="start from this set (default: the shipped one)")
    t.add_argument("--no-base", action="store_true", help="only the gestures given here")
    t.add_argument("--sim-builtin", action="store_true",
                   help="also the 13 built-in gestures from the simulated glove "
                        "(how the shipped set is made)")
    t.add_argument("--force", action="store_true", help="replace --out if it exists")
    t.add_argument("--hand", type=Path, default=None, help="hand-model file")
    t.set_defaults(func=_cmd_train)
    return p


@console_main("handtrack-gesture")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"handtrack-gesture: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
