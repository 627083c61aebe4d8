"""Frame sources for the camera agent: a V4L2 device, a video file, an image folder.

The simulated glove (`--source sim`) is `sim.source.SimSource`, with the same interface.

A source yields `Capture`s paced in real time. Opening problems raise `SourceError` with a
message for the user; a device that stops delivering raises `SourceLost` so the agent can
withdraw its liveliness token and retry.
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
        self._cap = cap

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def frames(self) -> Iterator[Capture]:
        while True:
            if self._cap is None:
                self.open()
            ok = self._cap.grab()
            t_ns = time.time_ns()  # exposure is just before grab() returns
            image = self._cap.retrieve()[1] if ok else None
            if image is None:
                self.close()
                raise SourceLost(f"video device {self.device} stopped delivering frames")
            yield Capture(t_ns, image)


class VideoFileSource:
    """A video file played at its own (or a given) frame rate, optionally looping."""

    kind = "video"

    def __init__(self, path: str, fps: float | None = None, loop: bool = False):
        self.path = path
        cap = cv2.VideoCapture(path)
        if not cap.isOpened():
            raise SourceError(f"cannot open video file {path} (missing, or not a video OpenCV can read)")
        file_fps = cap.get(cv2.CAP_PROP_FPS)
        cap.release()
        self.fps = fps or (file_fps if file_fps and file_fps > 0 else 30.0)
        self.loop = loop

    def close(self) -> None:
        pass

    def frames(self) -> Iterator[Capture]:
        period_ns = int(round(1e9 / self.fps))
        while True:
            cap = cv2.VideoCapture(self.path)
            t0 = time.time_ns()
            k = 0
            while True:
                ok, image = cap.read()
                if not ok:
                    break
                t_ns = t0 + k * period_ns
                sleep_until(t_ns)
                yield Capture(t_ns, image)
                k += 1
            cap.release()
            if not self.loop:
                return


class ImageFolderSource:
    """Sorted images of a folder at a fixed frame rate, optionally looping."""

    kind = "folder"

    def __init__(self, folder: str, fps: float = 30.0, loop: bool = False):
        files = sorted(f for f in glob.glob(os.path.join(folder, "*"))
                       if f.lower().endswith(IMAGE_EXTENSIONS))
        if not Path(folder).is_dir():
            raise SourceError(f"image folder {folder} does not exist")
        if not files:
            raise SourceError(f"image folder {folder} holds no images ({', '.join(IMAGE_EXTENSIONS)})")
        self.files, self.fps, self.loop = files, fps, loop

    def close(self) -> None:
        pass

    def frames(self) -> Iterator[Capture]:
        period_ns = int(round(1e9 / self.fps))
        while True:
            t0 = time.time_ns()
            for k, f in enumerate(self.files):
                image = cv2.imread(f, cv2.IMREAD_COLOR)
                if image is None:
                    continue  # unreadable file: skipped, the agent counts frames
                t_ns = t0 + k * period_ns
                sleep_until(t_ns)
                yield Capture(t_ns, image)
            if not self.loop:
                return


def first_video_device() -> str | None:
    devices = sorted(glob.glob("/dev/video*"))
    return devices[0] if devices else None
