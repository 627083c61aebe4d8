"""Frame sources for the camera agent: a V4L2 device, a video file, an image folder.

The simulated glove (`--source sim`) is `sim.source.SimSource`, with the same interface.

A source yields `Capture`s paced in real time and never falls behind it: a consumer slower
than the frame period gets the newest frame, and `Capture.skipped_before` says how many were
skipped before it (the agent counts them and leaves the gap in `seq`). Opening problems
raise `SourceError` with a message for the user; a device that stops delivering raises
`SourceLost` so the agent can withdraw its liveliness token and retry.
"""

from __future__ import annotations

import glob
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class SourceError(RuntimeError):
    """The source cannot be opened; the message says what to do."""


class SourceLost(RuntimeError):
    """A live source stopped delivering frames (unplugged device, dead stream)."""


@dataclass
class Capture:
    t_capture_ns: int
    image_bgr: np.ndarray | None  # None in the ideal-features sim mode
    truth: dict = field(default_factory=dict)  # sim only: reference pose, render ground truth
    skipped_before: int = 0  # frames the source dropped just before this one to stay current


def sleep_until(t_wall_ns: int) -> None:
    delay = (t_wall_ns - time.time_ns()) / 1e9
    if delay > 0:
        time.sleep(delay)


class DeviceSource:
    """A V4L2 camera, by index (`0`) or path (`/dev/video0`)."""

    kind = "device"

    def __init__(self, device: str, width_px: int | None = None, height_px: int | None = None,
                 fps: float | None = None):
        self.device = device
        self.width_px, self.height_px, self.fps = width_px, height_px, fps
        self.skipped = 0
        self._cap = None
        self.open()

    def open(self) -> None:
        dev: int | str = int(self.device) if str(self.device).isdigit() else self.device
        if isinstance(dev, str) and not os.path.exists(dev):
            raise SourceError(f"video device {dev} does not exist")
        cap = cv2.VideoCapture(dev, cv2.CAP_V4L2)
        if not cap.isOpened():
            raise SourceError(f"cannot open video device {self.device} (busy, or no permission?)")
        if self.width_px:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width_px)
        if self.height_px:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height_px)
        if self.fps:
            cap.set(cv2.CAP_PROP_FPS, self.fps)
        # One driver buffer: a consumer slower than the camera gets the newest frame (the
        # driver drops the rest), not a queue of old ones stamped as new.
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        self._cap = cap

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def frames(self) -> Iterator[Capture]:
        period_ns = 1e9 / self.fps if self.fps else None
        last_ns = None
        while True:
            if self._cap is None:
                self.open()
            ok = self._cap.grab()
            t_ns = time.time_ns()  # exposure is just before grab() returns
            image = self._cap.retrieve()[1] if ok else None
            if image is None:
                self.close()
                raise SourceLost(f"video device {self.device} stopped delivering frames")
            # Frames the driver dropped while we were busy: the gap in periods.
            skipped = 0
            if period_ns and last_ns is not None:
                skipped = max(0, int(round((t_ns - last_ns) / period_ns)) - 1)
                self.skipped += skipped
            last_ns = t_ns
            yield Capture(t_ns, image, skipped_before=skipped)


class VideoFileSource:
    """A video file played live: frame k is stamped `start + pts_k` (the container's
    timestamps, CAP_PROP_POS_MSEC, relative to the first frame; index / fps when the file has
    none or `fps` is given) and published at that wall-clock instant.

    `start_at_ns` (wall clock) is the shared start instant: several agents given the same one
    (`camera-agent --start-at`) replay their files in step, on one machine or several with
    synchronised clocks. Default: when playback begins. Live playback never falls behind the
    clock: a frame whose instant passed more than `max_late_s` (one frame period) ago is skipped (grabbed, not
    decoded), counted in `skipped` and in the next capture's `skipped_before`, so an agent that
    starts late or cannot keep up jumps to the current frame."""

    kind = "video"

    def __init__(self, path: str, fps: float | None = None, loop: bool = False,
                 start_at_ns: int | None = None, max_late_s: float | None = None):
        self.path = path
        cap = cv2.VideoCapture(path)
        if not cap.isOpened():
            raise SourceError(f"cannot open video file {path} (missing, or not a video OpenCV can read)")
        file_fps = cap.get(cv2.CAP_PROP_FPS)
        cap.release()
        self.use_pts = fps is None
        self.fps = fps or (file_fps if file_fps and file_fps > 0 else 30.0)
        self.loop = loop
        self.start_at_ns = start_at_ns
        # Up to one frame late is current: a scheduling hiccup under load does not skip a
        # frame, a consumer slower than the frame period does.
        self.max_late_ns = int((1.0 / self.fps if max_late_s is None else max_late_s) * 1e9)
        self.skipped = 0

    def close(self) -> None:
        pass

    def _offset_ns(self, cap, k: int, last_ns: int | None) -> int:
        """Frame k's time from the start (ns): its PTS if usable, else k / fps."""
        if self.use_pts:
            pts_ns = int(round(cap.get(cv2.CAP_PROP_POS_MSEC) * 1e6))
            if k == 0 or (last_ns is not None and pts_ns > last_ns):
                return pts_ns
        return int(round(k * 1e9 / self.fps))

    def frames(self) -> Iterator[Capture]:
        start = self.start_at_ns if self.start_at_ns is not None else time.time_ns()
        loop_ns = 0  # a loop restarts the file's timeline after its last frame
        while True:
            cap = cv2.VideoCapture(self.path)
            k, last_ns, first_ns, skipped = 0, None, None, 0
            while cap.grab():
                off = self._offset_ns(cap, k, last_ns)
                first_ns = off if first_ns is None else first_ns
                last_ns = off
                t_ns = start + loop_ns + off - first_ns
                k += 1
                if time.time_ns() - t_ns > self.max_late_ns:
                    skipped += 1  # its instant has passed: skip it to stay current
                    self.skipped += 1
                    continue
                ok, image = cap.retrieve()
                if not ok or image is None:
                    continue
                sleep_until(t_ns)
                yield Capture(t_ns, image, skipped_before=skipped)
                skipped = 0
            cap.release()
            if not self.loop or last_ns is None:
                return
            loop_ns += last_ns - first_ns + int(round(1e9 / self.fps))


class ImageFolderSource:
    """Sorted images of a folder at a fixed frame rate, optionally looping; image k is stamped
    `start + k / fps`, skipped when its instant has passed (as `VideoFileSource`)."""

    kind = "folder"

    def __init__(self, folder: str, fps: float = 30.0, loop: bool = False, start_at_ns: int | None = None):
        files = sorted(f for f in glob.glob(os.path.join(folder, "*"))
                       if f.lower().endswith(IMAGE_EXTENSIONS))
        if not Path(folder).is_dir():
            raise SourceError(f"image folder {folder} does not exist")
        if not files:
            raise SourceError(f"image folder {folder} holds no images ({', '.join(IMAGE_EXTENSIONS)})")
        self.files, self.fps, self.loop = files, fps, loop
        self.start_at_ns = start_at_ns
        self.skipped = 0

    def close(self) -> None:
        pass

    def frames(self) -> Iterator[Capture]:
        period_ns = 1e9 / self.fps
        start = self.start_at_ns if self.start_at_ns is not None else time.time_ns()
        n = 0  # images of every pass so far: a loop continues the timeline
        while True:
            skipped = 0
            for f in self.files:
                t_ns = start + int(round(n * period_ns))
                n += 1
                if time.time_ns() - t_ns > period_ns:
                    skipped += 1  # its instant has passed: skip it to stay current
                    self.skipped += 1
                    continue
                image = cv2.imread(f, cv2.IMREAD_COLOR)
                if image is None:
                    continue  # unreadable file: skipped, the agent counts frames
                sleep_until(t_ns)
                yield Capture(t_ns, image, skipped_before=skipped)
                skipped = 0
            if not self.loop:
                return


def parse_start_at(text: str, now_ns: int | None = None) -> int:
    """`--start-at` -> wall-clock ns: unix seconds (`1765900000.5`), an ISO time
    (`2026-12-17T03:00:00Z`; no zone = UTC), or `now+5s` / `now+500ms` / `now`."""
    import datetime as dt
    import decimal
    import re

    now_ns = time.time_ns() if now_ns is None else int(now_ns)
    t = text.strip()
    m = re.fullmatch(r"now(?:\s*\+\s*([0-9]*\.?[0-9]+)\s*(ms|s)?)?", t)
    if m:
        if m.group(1) is None:
            return now_ns
        return now_ns + int(round(float(m.group(1)) * (1e6 if m.group(2) == "ms" else 1e9)))
    try:
        value = decimal.Decimal(t)  # exact: a float loses the ns of a unix time
    except decimal.InvalidOperation:
        pass
    else:
        if not value.is_finite() or value <= 0:
            raise ValueError(f"--start-at {text!r}: unix seconds must be > 0")
        return int(value * 1_000_000_000)
    try:
        when = dt.datetime.fromisoformat(t.replace("Z", "+00:00"))
    except ValueError:
        raise ValueError(f"--start-at {text!r}: expected unix seconds, an ISO time "
                         "(2026-12-17T03:00:00Z) or now+5s") from None
    if when.tzinfo is None:
        when = when.replace(tzinfo=dt.UTC)
    return int(round(when.timestamp() * 1e9))


def first_video_device() -> str | None:
    devices = sorted(glob.glob("/dev/video*"))
    return devices[0] if devices else None
