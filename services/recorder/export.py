"""`recorder export-video`: one camera's recorded frames as a video file or an image folder.

    recorder export-video demo.mcap --camera cam0 --out cam0.avi       # MJPG AVI (or .mkv)
    recorder export-video demo.mcap --camera cam0 --out cam0/ --format png

The frames (raw `handtrack/<rig>/cam/<cam>/frame` stream) are written in capture-time order.
A video runs at --fps (default: the median frame interval of the recording) and its time base
is frame index / fps, so a frame slot the recording has no frame for (a camera that skipped
to stay current, a lost sample) is filled by repeating the frame before it, and the video
stays on the recording's clock (counted in the report; --no-fill-gaps writes only the
recorded frames, and every gap then shifts the later frames). PNG folders keep the exact
times: each image is named `<seq>_<t_capture_ns>.png`, which `handtrack-process` reads as the
capture times.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from common import keys
from common.keys import KeyKind
from common.messages import MessageError, decode
from services.recorder.mcapio import MSGPACK, RecordingFileError, open_summary

FOURCC = {".avi": "MJPG", ".mkv": "MJPG"}  # MJPG: written and read back by opencv-python-headless
EXIT_USAGE = 2
PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1]  # lossless either way; level 1 writes VGA about 3x faster than 3


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="recorder export-video", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", type=Path, metavar="FILE", help="a finished MCAP recording")
    p.add_argument("--camera", required=True, help="camera id, e.g. cam0")
    p.add_argument("--out", type=Path, required=True,
                   help="a .avi or .mkv file (MJPG), or a folder with --format png")
    p.add_argument("--format", choices=["video", "png"], default=None,
                   help="video or png (default: png when --out has no video suffix)")
    p.add_argument("--fps", type=float, default=None,
                   help="video frame rate (default: from the recorded frame intervals)")
    p.add_argument("--no-fill-gaps", action="store_true",
                   help="video: do not repeat frames into the slots the recording has no frame for")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--log-level", default="WARNING", help="(accepted for symmetry with the other commands)")
    return p


def recorded_frames(path: Path, cam_id: str):
    """[(t_capture_ns, seq, encoded bytes)] of `cam_id`, sorted by capture time."""
    f, reader, summary = open_summary(path)
    try:
        topics, cams = [], set()
        for ch in summary.channels.values():
            if ch.message_encoding != MSGPACK:
                continue
            try:
                parsed = keys.parse_key(ch.topic)
            except ValueError:
                continue
            if parsed.kind is KeyKind.FRAME:
                cams.add(parsed.cam_id)
                if parsed.cam_id == cam_id:
                    topics.append(ch.topic)
        if not topics:
            raise RecordingFileError(f"{path}: no frames of camera {cam_id} (cameras with frames: "
                                     f"{', '.join(sorted(cams)) or 'none'})", EXIT_USAGE)
        out = []
        for _s, _ch, message in reader.iter_messages(topics=topics, log_time_order=True):
            try:
                msg = decode(message.data)
            except MessageError:
                continue
            out.append((msg.t_capture_ns, msg.seq, msg.data))
        out.sort(key=lambda x: x[0])
        return out
    finally:
        f.close()


def export_video(path: Path, cam_id: str, out: Path, fmt: str | None = None, fps: float | None = None,
                 overwrite: bool = False, fill_gaps: bool = True) -> dict:
    fmt = fmt or ("video" if out.suffix.lower() in FOURCC else "png")
    if fmt == "video" and out.suffix.lower() not in FOURCC:
        raise RecordingFileError(f"--out {out}: a video needs the suffix {' or '.join(FOURCC)}", EXIT_USAGE)
    if out.exists() and not overwrite and (fmt == "video" or any(out.iterdir())):
        raise RecordingFileError(f"{out}: already exists (use --overwrite to replace it)", EXIT_USAGE)
    frames = recorded_frames(path, cam_id)
    t = np.array([x[0] for x in frames], np.int64)
    seqs = np.array([x[1] for x in frames], np.int64)
    dt = np.diff(t)
    period_ns = float(np.median(dt)) if dt.size else 1e9 / 30
    rate = fps or (1e9 / period_ns if period_ns > 0 else 30.0)
    gaps = int(np.sum(np.maximum(np.diff(seqs) - 1, 0))) if seqs.size > 1 else 0
    writer = None
    if fmt == "png":
        out.mkdir(parents=True, exist_ok=True)
    written = filled = 0
    slot_ns = 1e9 / rate
    last_slot, last_image = None, None
    try:
        for t_ns, seq, data in frames:
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if image is None:
                continue
            if fmt == "png":
                if not cv2.imwrite(str(out / f"{seq:06d}_{t_ns}.png"), image, PNG_FAST):
                    raise RecordingFileError(f"{out}: cannot write images there", EXIT_USAGE)
            else:
                if writer is None:
                    h, w = image.shape[:2]
                    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*FOURCC[out.suffix.lower()]),
                                             rate, (w, h))
                    if not writer.isOpened():
                        raise RecordingFileError(f"{out}: OpenCV cannot write this video", EXIT_USAGE)
                slot = int(round((t_ns - int(t[0])) / slot_ns))
                if fill_gaps and last_slot is not None:
                    for _ in range(slot - last_slot - 1):  # the recording has no frame for these slots
                        writer.write(last_image)
                        filled += 1
                last_slot, last_image = slot, image
                writer.write(image)
            written += 1
    finally:
        if writer is not None:
            writer.release()
    return {"camera": cam_id, "frames": written, "filled": filled, "fps": rate, "seq_gaps": gaps,
            "out": str(out),
            "format": fmt, "first_t_capture_ns": int(t[0]) if t.size else None,
            "last_t_capture_ns": int(t[-1]) if t.size else None}


def cmd_export_video(args: argparse.Namespace) -> int:
    try:
        r = export_video(args.file, args.camera, args.out, args.format, args.fps, args.overwrite,
                         not args.no_fill_gaps)
    except RecordingFileError as exc:
        print(f"recorder export-video: error: {exc}", file=sys.stderr)
        return exc.exit_code
    gaps = f"; {r['seq_gaps']} frames were lost in the recording" if r["seq_gaps"] else ""
    if r["filled"]:
        gaps += f"; {r['filled']} empty frame slots filled with the frame before"
    print(f"wrote {r['frames']} frames of {r['camera']} to {r['out']} ({r['format']}, {r['fps']:.3f} fps, "
          f"first t_capture_ns {r['first_t_capture_ns']}){gaps}")
    return 0


__all__ = ["build_parser", "cmd_export_video", "export_video", "recorded_frames"]
