"""Recorded inputs of `handtrack-process`: one video file or image folder per camera, and its
time base.

Time base of a camera (the file's own clock, before its offset):
- a video file: the container's presentation timestamps (`cv2.CAP_PROP_POS_MSEC` after each
  read) when they increase from frame to frame, else frame index / fps (the file's fps, or
  `--fps CAM=R`, which always forces index / fps);
- an image folder: the capture time in the names when every image is named
  `<index>_<t_capture_ns>.<ext>` (what `recorder export-video --format png` writes), else
  the sorted names at index / fps (30 unless `--fps`).
A camera's capture time on the common timeline is its file time + its offset.
"""

from __future__ import annotations

import glob
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
STAMPED_NAME = re.compile(r"^(\d+)_(\d{1,19})$")  # <index>_<t_capture_ns>
DEFAULT_FPS = 30.0


class InputError(ValueError):
    """A bad input (file, option value); the message is one line for the user."""


def parse_camera_spec(spec: str, what: str) -> tuple[str, str]:
    """'cam1=value' -> ('cam1', 'value')."""
    cam, sep, value = spec.partition("=")
    if not sep or not cam or not value:
        raise InputError(f"{what} {spec!r}: expected CAM=VALUE, e.g. cam1=+12.5ms")
    return cam.strip(), value.strip()


_OFFSET = re.compile(r"^([+-]?(?:\d+(?:\.\d*)?|\.\d+))\s*(ns|us|ms|s|f)$")
_UNIT_NS = {"ns": 1.0, "us": 1e3, "ms": 1e6, "s": 1e9}


def parse_offset(text: str, frame_period_ns: float) -> int:
    """'+12.5ms', '-3f' (frames of this camera), '0.2s', '-400us', '1000ns' -> nanoseconds."""
    m = _OFFSET.match(text.strip())
    if m is None:
        raise InputError(f"offset {text!r}: expected a signed number with a unit ns, us, ms, s or f "
                         "(frames), e.g. +12.5ms or -3f")
    value, unit = float(m.group(1)), m.group(2)
    return int(round(value * (frame_period_ns if unit == "f" else _UNIT_NS[unit])))


def parse_fps(text: str) -> float:
    try:
        fps = float(text)
    except ValueError:
        raise InputError(f"fps {text!r}: expected a number of frames per second, e.g. 30") from None
    if not (np.isfinite(fps) and fps > 0):
        raise InputError(f"fps {text!r}: expected a number > 0")
    return fps


@dataclass
class Frame:
    index: int  # frame number in the file, from 0
    t_file_ns: int  # on the file's own time base (before the camera's offset)
    image_bgr: np.ndarray


class CameraInput:
    """One camera's recording: opened and checked at construction, read by `frames()`."""

    def __init__(self, cam_id: str, path: str | Path, fps: float | None = None):
        self.cam_id, self.path = cam_id, Path(path)
        self.forced_fps = fps
        if not self.path.exists():
            raise InputError(f"camera {cam_id}: {self.path}: no such file or folder")
        self.kind = "folder" if self.path.is_dir() else "video"
        if self.kind == "folder":
            self.files = sorted(f for f in glob.glob(os.path.join(self.path, "*"))
                                if f.lower().endswith(IMAGE_EXTENSIONS))
            if not self.files:
                raise InputError(f"camera {cam_id}: {self.path}: the folder holds no images "
                                 f"({', '.join(IMAGE_EXTENSIONS)})")
            stamps = [STAMPED_NAME.match(Path(f).stem) for f in self.files]
            self.stamped = fps is None and all(stamps)
            if self.stamped:  # the names' index order, not the lexical one
                order = sorted(range(len(self.files)), key=lambda i: int(stamps[i].group(1)))
                self.files = [self.files[i] for i in order]
                self._stamps_ns = [int(stamps[i].group(2)) for i in order]
            self.fps = fps or (self._fps_from_stamps() if self.stamped else None) or DEFAULT_FPS
            self.frame_count = len(self.files)
            self.time_base = "file names" if self.stamped else f"index / {self.fps:g} fps"
            first = cv2.imread(self.files[0], cv2.IMREAD_COLOR)
            if first is None:
                raise InputError(f"camera {cam_id}: {self.files[0]}: not an image OpenCV can read")
            self.size_px = (first.shape[1], first.shape[0])
        else:
            cap = cv2.VideoCapture(str(self.path))
            ok, image = cap.read() if cap.isOpened() else (False, None)
            self.size_px = (image.shape[1], image.shape[0]) if ok else (0, 0)
            file_fps = cap.get(cv2.CAP_PROP_FPS) if ok else 0.0
            count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if ok else 0
            stamps = []
            for _ in range(3):  # do the container timestamps increase?
                if not ok:
                    break
                stamps.append(cap.get(cv2.CAP_PROP_POS_MSEC))
                ok, image = cap.read()
            cap.release()
            if not stamps:
                raise InputError(f"camera {cam_id}: {self.path}: not a video OpenCV can read")
            self.stamped = fps is None and len(stamps) >= 2 and bool(np.all(np.diff(stamps) > 0))
            self.fps = fps or (file_fps if file_fps and file_fps > 0 else DEFAULT_FPS)
            self.frame_count = max(count, 0)
            self.time_base = "container timestamps (PTS)" if self.stamped else f"index / {self.fps:g} fps"

    def _fps_from_stamps(self) -> float | None:
        if len(self._stamps_ns) < 2:
            return None
        dt = float(np.median(np.diff(self._stamps_ns)))
        return 1e9 / dt if dt > 0 else None

    @property
    def frame_period_ns(self) -> float:
        return 1e9 / self.fps

    def frames(self, start: int = 0) -> Iterator[Frame]:
        """Every frame from index `start` on, in file order (unreadable images are skipped)."""
        period = self.frame_period_ns
        if self.kind == "folder":
            for k in range(start, len(self.files)):
                image = cv2.imread(self.files[k], cv2.IMREAD_COLOR)
                if image is None:
                    continue
                t = self._stamps_ns[k] if self.stamped else int(round(k * period))
                yield Frame(k, t, image)
            return
        cap = cv2.VideoCapture(str(self.path))
        try:
            k = 0
            while True:
                ok, image = cap.read()
                if not ok:
                    return
                if k >= start:
                    t = int(round(cap.get(cv2.CAP_PROP_POS_MSEC) * 1e6)) if self.stamped \
                        else int(round(k * period))
                    yield Frame(k, t, image)
                k += 1
        finally:
            cap.release()


__all__ = ["CameraInput", "Frame", "InputError", "parse_camera_spec", "parse_fps", "parse_offset"]
