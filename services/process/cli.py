"""`handtrack-process`: fuse recorded videos of several cameras offline.

    handtrack-process --rig rig.toml --camera cam0=left.avi --camera cam1=right.avi --out s.mcap
    handtrack-process ... --offset cam1=+12.5ms        # cam1's video started 12.5 ms late
    handtrack-process ... --offset cam1=-3f            # ... or 3 frames early
    handtrack-process ... --find-offsets               # estimate the offsets from the videos

Each camera's frames go through the camera agent's feature extraction, frames of the
cameras are paired by nearest capture time (within half a frame period), and each frame
set goes through fusion-service's tracker. Every frame is processed (nothing is skipped to
keep up), as fast as the CPU allows. Output: an MCAP file like the recorder's (raw msgpack
streams for `recorder replay` + the Foxglove view; `recorder info` reads it) and the pose
table as CSV and JSON.

Time base: a camera's capture time = start + its file time + its offset. The file time is
the video's container timestamps (PTS) when it has them, else frame index / fps (the
file's fps, or --fps CAM=R, which forces index / fps); an image folder named
<index>_<t_capture_ns>.png (what `recorder export-video --format png` writes) carries
absolute times, other folders use index / fps. The offset (--offset CAM=VALUE, units ns,
us, ms, s, or f = frames of that camera) moves a camera that started recording at a
different moment: +X means its frame at file time T shows the instant T + X.

Several gloves (`--hand right --hand left`, or `--hand both`): every glove's features are
extracted from each frame and each hand is tracked on its own, as fusion-service does; the
first hand's poses go on .../fusion/pose, each further hand's on .../fusion/pose/<hand_id>,
and the pose tables get a `hand_id` column (one row per hand and frame set). --find-offsets
uses the first hand's palm markers.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from common import keys
from common.config import ConfigError
from common.hand_model import JOINT_DOF_NAMES, load_hands
from common.obs_model import ObservationModel, PosturePrior, load_default_prior
from common.rig import load_rig
from services.fusion.hands import MultiHandTracker
from services.fusion.service import FusionService
from services.fusion.tracker import Mode, Tracker, TrackerConfig
from services.process.inputs import CameraInput, InputError, parse_camera_spec, parse_fps, parse_offset
from services.process.offsets import SIGNALS, estimate_offset
from services.process.pipeline import (
    CameraStream,
    ExtractorSpec,
    FrameSets,
    OfflineRecording,
    ProcessingError,
    RecordingProcess,
    frame_msg,
    info_msg,
    merge_by_time,
    restamp_pose,
    stamped_features,
    track_of,
)

log = logging.getLogger("handtrack-process")
PROG = "handtrack-process"
EXIT_USAGE = 2
INFO_PERIOD_NS = 1_000_000_000  # camera info and fusion status, as the live services send them
ROOT_COLUMNS = ("root_tx_m", "root_ty_m", "root_tz_m", "root_rx_rad", "root_ry_rad", "root_rz_rad")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--camera", action="append", default=[], metavar="CAM=PATH", required=True,
                   help="a camera id of the rig and its video file or image folder; once per camera. The "
                        "first is the reference of --find-offsets")
    p.add_argument("--rig", type=Path, required=True,
                   help="rig file (TOML, as camera-agent takes it): every camera's intrinsics and, for "
                        "type2, extrinsics")
    p.add_argument("--out", type=Path, required=True, help="the MCAP file to write")
    p.add_argument("--csv", type=Path, default=None, help="pose table as CSV (default: OUT with .poses.csv)")
    p.add_argument("--json", type=Path, default=None,
                   help="pose table and run summary as JSON (default: OUT with .poses.json)")
    p.add_argument("--overwrite", action="store_true", help="replace existing output files")
    p.add_argument("--mode", choices=[m.value for m in Mode], default=Mode.TYPE2.value,
                   help="as fusion-service: single, type1 (extrinsics unknown), type2 (extrinsics known; "
                        "default)")
    p.add_argument("--reference-cam", default=None, help="single/type1: the camera the pose is reported in")
    p.add_argument("--hand", action="append", default=None, metavar="FILE",
                   help="hand-model file, or `right` / `left` for the shipped hands, `both` for the two "
                        "(default: right); once per glove to track several hands")
    p.add_argument("--prior", type=Path, default=None, help="posture prior JSON (default: shipped)")
    p.add_argument("--ring-classifier", type=Path, default=None,
                   help="fingertip ring classifier (as camera-agent; default: the shipped sim-glove model)")
    p.add_argument("--glove-colour", type=Path, default=None,
                   help="glove colour model (as camera-agent; default: the simulated glove's ranges)")
    p.add_argument("--max-predict-s", type=float, default=0.5, help="as fusion-service (0.5)")
    t = p.add_argument_group("time base")
    t.add_argument("--fps", action="append", default=[], metavar="CAM=R",
                   help="use frame index / R for this camera, ignoring the file's timestamps")
    t.add_argument("--offset", action="append", default=[], metavar="CAM=VALUE",
                   help="add VALUE to this camera's times, e.g. cam1=+12.5ms, cam1=-3f (frames), cam1=0.2s")
    t.add_argument("--start-ns", type=int, default=None,
                   help="capture time (ns since the Unix epoch) of file time 0 (default: the oldest input's "
                        "modification time, whole seconds)")
    t.add_argument("--tolerance-ms", type=float, default=None,
                   help="frames at most this far apart form one frame set (default: half the shortest "
                        "frame period)")
    o = p.add_argument_group("offset estimation")
    o.add_argument("--find-offsets", action="store_true",
                   help="estimate each camera's offset against the first camera from the videos (the palm "
                        "marker seen by both, or a brightness flash) and use it; a camera with --offset "
                        "keeps its given offset")
    o.add_argument("--offset-window-s", type=float, default=20.0,
                   help="estimate from the first S seconds of each video (20)")
    o.add_argument("--max-offset-s", type=float, default=5.0, help="search offsets up to +-S seconds (5)")
    o.add_argument("--offset-signal", choices=SIGNALS, default="auto",
                   help="marker, brightness, or auto: the one with the clearer peak (auto)")
    o.add_argument("--min-confidence", type=float, default=0.3,
                   help="--find-offsets: an estimate below this confidence is reported but not used (0.3)")
    r = p.add_argument_group("run")
    r.add_argument("--jobs", type=int, default=None,
                   help="0: everything in this process; N >= 1: feature extraction in one process per "
                        "camera and the MCAP writing in another (default: 1 if the machine has 2 or more "
                        "cores)")
    r.add_argument("--no-frames", action="store_true", help="do not write the images into the MCAP")
    r.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality of the recorded frames (90)")
    r.add_argument("--rig-name", default="default", help="rig name in the recorded keys (default)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--log-level", default="WARNING", help="DEBUG, INFO, WARNING (WARNING)")
    return p


def _fail(text: str) -> int:
    print(f"{PROG}: error: {text}", file=sys.stderr)
    return EXIT_USAGE


def _warn(text: str) -> None:
    print(f"{PROG}: warning: {text}", file=sys.stderr)


def _specs(values: list[str], what: str, cams: list[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for v in values:
        cam, value = parse_camera_spec(v, what)
        if cam not in cams:
            raise InputError(f"{what} {v!r}: camera {cam} is not one of the --camera ids ({', '.join(cams)})")
        if cam in out:
            raise InputError(f"{what}: camera {cam} given twice")
        out[cam] = value
    return out


def _fmt_offset(ns: int, period_ns: float) -> str:
    return f"{ns / 1e6:+.1f} ms ({ns / period_ns:+.2f} frames)"


def start_offset_warning(est, period_ns: float) -> str | None:
    n = est.whole_frames
    if n is None:
        return None
    later = "later" if n > 0 else "earlier"
    return (f"{est.cam_id} starts {abs(n)} frames ({abs(n) * period_ns / 1e6:.1f} ms) {later} than "
            f"{est.reference} (confidence {est.confidence:.2f}): a start-time difference between the files")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return run(args)
    except (InputError, ConfigError, FileNotFoundError) as exc:
        return _fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    except ProcessingError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted before any frame set was processed", file=sys.stderr)
        return 130


def run(args) -> int:  # noqa: C901 (one straight pipeline)
    t_start = time.perf_counter()
    pairs = [parse_camera_spec(c, "--camera") for c in args.camera]
    cams = [c for c, _ in pairs]
    if len(set(cams)) != len(cams):
        raise InputError("--camera: a camera id is given twice")
    rig = load_rig(args.rig)
    for cid in cams:
        if cid not in rig.cameras:
            raise InputError(f"--camera {cid}: no [[camera]] with id = {cid!r} in {args.rig} "
                             f"(the rig has {', '.join(rig.camera_ids)})")
    mode = Mode(args.mode)
    if mode == Mode.TYPE2:
        no_ext = [c for c in cams if rig.cameras[c].cam2world is None]
        if no_ext:
            raise InputError(f"--mode type2 needs extrinsics (cam2world) for {', '.join(no_ext)} in "
                             f"{args.rig}; use --mode type1 without them")
    if mode == Mode.SINGLE and len(cams) > 1 and args.reference_cam is None:
        args.reference_cam = cams[0]
    if args.reference_cam is not None and args.reference_cam not in cams:
        raise InputError(f"--reference-cam {args.reference_cam}: not one of the --camera ids")
    fps = {c: parse_fps(v) for c, v in _specs(args.fps, "--fps", cams).items()}
    inputs = {c: CameraInput(c, path, fps.get(c)) for c, path in pairs}
    for c, inp in inputs.items():
        cam = rig.cameras[c]
        if inp.size_px != (cam.width_px, cam.height_px):
            raise InputError(f"camera {c}: {inp.path} has {inp.size_px[0]}x{inp.size_px[1]} frames but the "
                             f"rig says {cam.width_px}x{cam.height_px}")
    offsets = {c: 0 for c in cams}
    given = _specs(args.offset, "--offset", cams)
    for c, v in given.items():
        offsets[c] = parse_offset(v, inputs[c].frame_period_ns)
    if args.jpeg_quality < 1 or args.jpeg_quality > 100:
        raise InputError(f"--jpeg-quality {args.jpeg_quality}: expected 1..100")
    csv_path = args.csv or args.out.with_suffix(".poses.csv")
    json_path = args.json or args.out.with_suffix(".poses.json")
    for path in (args.out, csv_path, json_path):
        if path.exists() and not args.overwrite:
            raise InputError(f"{path}: already exists (use --overwrite to replace it)")
    try:
        hands = load_hands(args.hand)
        hand = hands[0]
        prior = PosturePrior.load(args.prior) if args.prior else load_default_prior()
        spec = ExtractorSpec(hand, args.ring_classifier, args.glove_colour,
                             hands=tuple(hands) if len(hands) > 1 else ())
        spec.build()  # a bad classifier or colour file fails here, once, with its message
    except (ValueError, OSError) as exc:  # model files: their loaders name the file and the problem
        raise InputError(str(exc)) from None
    start_ns = args.start_ns
    if start_ns is None:
        start_ns = int(min(os.stat(inputs[c].path).st_mtime for c in cams)) * 1_000_000_000
    # absolute file times (stamped image folders) do not get the start added
    base = {c: 0 if (inputs[c].kind == "folder" and inputs[c].stamped) else start_ns for c in cams}
    periods = {c: inputs[c].frame_period_ns for c in cams}
    tolerance_ns = int(args.tolerance_ms * 1e6) if args.tolerance_ms is not None else \
        int(min(periods.values()) / 2)

    use_process = (args.jobs if args.jobs is not None else (1 if (os.cpu_count() or 1) >= 2 else 0)) > 0
    quality = None if args.no_frames else args.jpeg_quality
    streams = {c: CameraStream(inputs[c], rig.cameras[c], spec, quality, use_process) for c in cams}
    total = sum(inputs[c].frame_count for c in cams) or None
    from tqdm import tqdm

    bar = tqdm(total=total, unit="frame", desc=PROG, file=sys.stderr, disable=args.no_progress,
               mininterval=0.5, dynamic_ncols=True)
    try:
        # --- the first window of every camera: offsets ------------------------------------
        window_ns = int(args.offset_window_s * 1e9)
        heads: dict[str, list] = {c: [] for c in cams}
        iters = {c: iter(streams[c]) for c in cams}
        for c in cams:
            for item in iters[c]:
                heads[c].append(item)
                bar.update(1)
                if item.t_file_ns - heads[c][0].t_file_ns >= window_ns:
                    break
        estimates, warnings = [], []
        ref = cams[0]

        def estimate(cid: str):
            tr_ref = track_of(heads[ref], offsets[ref], rig.cameras[ref], periods[ref])
            tr = track_of(heads[cid], offsets[cid], rig.cameras[cid], periods[cid])
            if tr_ref is None or tr is None:
                return None
            return estimate_offset(ref, tr_ref, cid, tr, args.max_offset_s * 1e9, args.offset_signal)

        for cid in cams[1:]:
            if args.find_offsets and cid not in given:
                est = estimate(cid)
                if est is None:
                    _warn(f"--find-offsets: {cid}: no signal shared with {ref} in the first "
                          f"{args.offset_window_s:g} s; offset left at "
                          f"{_fmt_offset(offsets[cid], periods[ref])}")
                    continue
                used = est.confidence >= args.min_confidence
                print(f"{PROG}: offset {cid} = {_fmt_offset(offsets[cid] + est.offset_ns, periods[ref])} "
                      f"against {ref} (signal {est.signal}, confidence {est.confidence:.2f}"
                      f"{'' if used else ', too low: not used'})", file=sys.stderr)
                estimates.append(est.as_dict() | {"used": used, "kind": "estimate"})
                w = start_offset_warning(est, periods[ref])
                if w and used:
                    warnings.append({"camera": cid, "reference": ref, "frames": est.whole_frames, "text": w})
                    _warn(w + "; the estimated offset is applied")
                if used:
                    offsets[cid] += est.offset_ns
            else:  # a check of the offsets as given: a whole-frame residual is a start-time error
                est = estimate(cid)
                if est is None:
                    continue
                estimates.append(est.as_dict() | {"used": False, "kind": "check"})
                w = start_offset_warning(est, periods[ref])
                if w and est.confidence >= args.min_confidence:
                    text = (f"with the offsets given, {w.replace(' starts ', ' looks ', 1)}; "
                            f"re-run with --find-offsets or --offset "
                            f"{cid}={(offsets[cid] / periods[cid] + est.whole_frames):+.0f}f")
                    warnings.append({"camera": cid, "reference": ref, "frames": est.whole_frames,
                                     "text": text})
                    _warn(text)
        times = {c: base[c] + offsets[c] for c in cams}
        for c in cams:
            if heads[c] and heads[c][0].t_file_ns + times[c] < 0:
                raise InputError(f"camera {c}: its offset puts its first frame before 1970; pass --start-ns")

        # --- frame sets, fusion, output ---------------------------------------------------
        def rest(c):
            yield from heads[c]
            for item in iters[c]:
                bar.update(1)
                yield item

        config = TrackerConfig(mode=mode, max_predict_s=args.max_predict_s, reference_cam=args.reference_cam)
        tracker = MultiHandTracker(hands, [Tracker(h, ObservationModel(h, prior=prior), config)
                                           for h in hands])
        several = len(hands) > 1
        pose_keys = [keys.fusion_pose(args.rig_name, None if i == 0 else h.hand_id)
                     for i, h in enumerate(hands)]
        cameras = {c: rig.cameras[c] for c in cams}
        sets = FrameSets(cams, tolerance_ns)
        service = FusionService(tracker, mode, args.rig_name, sets.sync, cameras)
        meta = {"process.cameras": json.dumps({c: str(inputs[c].path) for c in cams}),
                "process.offsets_ns": json.dumps(offsets), "process.mode": mode.value}
        rec = (RecordingProcess if use_process else OfflineRecording)(args.out, args.rig_name, hands,
                                                                      args.overwrite, meta)
        rows: list[dict] = []
        info_due = {c: None for c in cams}
        status_due = None
        frames_read = {c: 0 for c in cams}
        paired_frames = {c: 0 for c in cams}
        n_sets = n_complete = 0

        def on_sets(ready, now_ns):
            nonlocal n_sets, n_complete, status_due
            for fs in ready:
                n_sets += 1
                n_complete += len(fs.items) == len(cams)
                t0 = time.perf_counter()
                poses = service.process_all(replace(fs, items={c: it[0] for c, it in fs.items.items()}))
                fusion_ns = int((time.perf_counter() - t0) * 1e9)
                for c in fs.items:
                    paired_frames[c] += 1
                service.counters["frame_sets"] += 1
                if not poses:
                    continue
                t_pub = max(fs.t_capture_ns_by_cam.values()) + fusion_ns
                frames = {c: fs.items[c][1] for c in fs.items}
                for h, key, pose in zip(hands, pose_keys, poses, strict=True):
                    pose = restamp_pose(pose, t_pub)
                    rec.write(key, pose, t_pub)
                    rows.append(_row(pose, frames, fs.t_capture_ns_by_cam, cams,
                                     h.hand_id if several else None))
                rec.last_log_ns = max(rec.last_log_ns, t_pub)
                if status_due is None or t_pub >= status_due:
                    st = service.status_msg()
                    st = replace(st, t_publish_ns=t_pub)
                    rec.write(keys.fusion_status(args.rig_name), st, t_pub)
                    status_due = t_pub + INFO_PERIOD_NS
            rec.tick(now_ns, static=False)

        def handle(t: int, item) -> None:
            c = item.cam_id
            frames_read[c] += 1
            if info_due[c] is None or t >= info_due[c]:
                rec.write(keys.cam_info(args.rig_name, c), info_msg(rig.cameras[c], max(t - 1, 0),
                          f"rig:{args.rig}"), max(t - 1, 0))
                info_due[c] = t + INFO_PERIOD_NS
            feat = stamped_features(item, t)
            rec.write(keys.cam_features(args.rig_name, c), feat, feat.t_publish_ns)
            if item.jpeg is not None:
                rec.write(keys.cam_frame(args.rig_name, c), frame_msg(item, t, rig.cameras[c]),
                          feat.t_publish_ns)
            rec.last_log_ns = max(rec.last_log_ns, feat.t_publish_ns)
            on_sets(sets.add(c, t, (feat, item.index)), t)

        interrupted = False
        try:
            for t, item in merge_by_time({c: rest(c) for c in cams}, times):
                handle(t, item)
        except KeyboardInterrupt:
            interrupted = True
            _warn("interrupted: finishing the outputs with the frames processed so far")
        except BaseException:
            rec.abandon()  # an incomplete file is not left behind on an error
            raise
        on_sets(sets.finish(), rec.last_log_ns + 10**9)
        elapsed = time.perf_counter() - t_start
        sync_counters = sets.sync.counters()
        duration_s = max((max(r["t_capture_ns"] for r in rows) - min(r["t_capture_ns"] for r in rows)) / 1e9
                         + min(periods.values()) / 1e9, 1e-9) if rows else 0.0
        n_frames = sum(frames_read.values())
        hand_rows = [(h.hand_id, h.side, [r for r in rows if r.get("hand_id", hand.hand_id) == h.hand_id])
                     for h in hands]
        summary = {
            "cameras": {c: {"path": str(inputs[c].path), "kind": inputs[c].kind,
                            "time_base": inputs[c].time_base, "fps": inputs[c].fps, "frames": frames_read[c],
                            "frames_in_sets": paired_frames[c], "offset_ns": offsets[c],
                            "offset_given": given.get(c)} for c in cams},
            "reference": cams[0], "mode": mode.value, "start_ns": start_ns, "tolerance_ns": tolerance_ns,
            "offset_estimates": estimates, "start_offset_warnings": warnings,
            "frame_sets": n_sets, "frame_sets_all_cameras": n_complete, "poses": len(rows),
            "status": _status_counts(rows),
            "hands": {hid: {"side": side, "poses": len(hr), "status": _status_counts(hr)}
                      for hid, side, hr in hand_rows},
            "sync": sync_counters, "fusion_counters": dict(service.counters),
            "duration_s": duration_s, "processing_s": elapsed,
            "frames_per_s": n_frames / elapsed if elapsed > 0 else None,
            "realtime_factor": duration_s / elapsed if elapsed > 0 else None,
            "jobs": len(cams) if use_process else 0, "interrupted": interrupted,
            "outputs": {"mcap": str(args.out), "csv": str(csv_path), "json": str(json_path)},
        }
        rec.close({"process_summary": json.dumps({k: summary[k]
                                                  for k in ("frame_sets", "poses", "duration_s")})})
    finally:
        bar.close()
        for s in streams.values():
            s.close()
    _write_tables(rows, cams, csv_path, json_path, summary, several)
    tracking = ", ".join(f"{hid} {h['status']['tracking']}" for hid, h in summary["hands"].items()) \
        if several else str(summary["status"]["tracking"])
    print(f"{PROG}: {n_sets} frame sets ({n_complete} with every camera) from {n_frames} frames, "
          f"{len(rows)} poses ({tracking} tracking) in {elapsed:.1f} s: "
          f"{summary['frames_per_s']:.1f} frames/s, {summary['realtime_factor']:.2f}x real time; wrote "
          f"{args.out}, {csv_path}, {json_path}", file=sys.stderr)
    return 130 if interrupted else 0


def _status_counts(rows: list[dict]) -> dict[str, int]:
    return {s: sum(r["status"] == s for r in rows) for s in ("tracking", "predicted", "lost")}


def table_columns(cams: list[str], with_hand_id: bool = False) -> list[str]:
    return (["t_capture_ns", "t_s"] + (["hand_id"] if with_hand_id else [])
            + ["status", "cameras_used", "frame_id"]
            + [f"frame_{c}" for c in cams] + [f"t_{c}_ns" for c in cams] + list(ROOT_COLUMNS)
            + [f"{n}_rad" for n in JOINT_DOF_NAMES])


def _row(pose, frames: dict[str, int], t_by_cam: dict[str, int], cams: list[str], hand_id: str | None = None
         ) -> dict:
    vec = pose.to_pose_vector()
    row = {"t_capture_ns": pose.t_capture_ns, "status": str(pose.status.value if hasattr(pose.status, "value")
                                                                else pose.status),
           "cameras_used": list(pose.cameras_used), "frame_id": pose.frame_id}
    if hand_id is not None:
        row["hand_id"] = hand_id
    for c in cams:
        row[f"frame_{c}"] = frames.get(c)
        row[f"t_{c}_ns"] = t_by_cam.get(c)
    for k, name in enumerate(ROOT_COLUMNS):
        row[name] = float(vec[k])
    for k, name in enumerate(JOINT_DOF_NAMES):
        row[f"{name}_rad"] = float(vec[6 + k])
    return row


def _write_tables(rows: list[dict], cams: list[str], csv_path: Path, json_path: Path, summary: dict,
                  with_hand_id: bool = False) -> None:
    cols = table_columns(cams, with_hand_id)
    t0 = rows[0]["t_capture_ns"] if rows else 0
    for r in rows:
        r["t_s"] = (r["t_capture_ns"] - t0) / 1e9
    with open(csv_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow(["" if r[c] is None else (";".join(r[c]) if c == "cameras_used" else
                                                 (f"{r[c]:.9g}" if isinstance(r[c], float) else r[c]))
                        for c in cols])
    doc = {"summary": summary, "columns": cols, "joint_names": list(JOINT_DOF_NAMES),
           "poses": [{c: r[c] for c in cols} for r in rows]}
    with open(json_path, "w") as f:
        json.dump(doc, f, indent=1, allow_nan=False, default=_json_default)


def _json_default(x):
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating):
        return float(x)
    raise TypeError(type(x).__name__)


if __name__ == "__main__":
    raise SystemExit(main())
