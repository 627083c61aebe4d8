"""Board views from a running camera agent's frame stream (`intrinsics --live`).

Subscribes to `handtrack/<rig>/cam/<cam_id>/frame` (latest frame wins), keeps frames where the
ChArUco board is found with enough corners and that differ from the views already kept (the
board must move between views), until `n_views` are collected or the time runs out.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from common import keys
from common.messages import MessageError, decode
from common.transport import open_session, recv_timeout, sample_payload, subscribe_ring
from services.calibrate.board import BoardSpec, CalibrationError, detect_board


class LiveCollectionError(CalibrationError):
    """Not enough distinct board views arrived in time."""


def collect_live_views(zenoh_config, rig_name: str, cam_id: str, spec: BoardSpec, n_views: int,
                       min_corners: int = 8, min_shift_px: float = 15.0, timeout_s: float = 120.0,
                       progress: bool = True) -> list[np.ndarray]:
    """Distinct board views (BGR images) from the agent's stream."""
    from tqdm import tqdm

    key = keys.cam_frame(rig_name, cam_id)
    views: list[np.ndarray] = []
    kept_corners: list[tuple[np.ndarray, np.ndarray]] = []  # (ids, corners) of each kept view
    frames = 0
    deadline = time.monotonic() + timeout_s
    with open_session(zenoh_config) as session:  # (the bar after it: a failed open is one line)
        bar = tqdm(total=n_views, desc=f"board views from {cam_id}", unit="view", disable=not progress)
        sub = subscribe_ring(session, key, capacity=2)
        try:
            while len(views) < n_views and time.monotonic() < deadline:
                sample = recv_timeout(sub, 0.5)
                if sample is None:
                    continue
                try:
                    msg = decode(sample_payload(sample), "frame")
                except MessageError:
                    continue
                image = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
                frames += 1
                if image is None:
                    continue
                det = detect_board(image, spec)
                if len(det) < min_corners:
                    continue
                if any(_shift_px(det, ids, corners) < min_shift_px for ids, corners in kept_corners):
                    continue  # the board has not moved enough since a kept view
                kept_corners.append((det.ids.copy(), det.corners_px.copy()))
                views.append(image)
                bar.update(1)
        finally:
            sub.undeclare()
            bar.close()
    if len(views) < n_views:
        raise LiveCollectionError(
            f"only {len(views)} of {n_views} distinct board views from {key} in {timeout_s:.0f} s "
            f"({frames} frames received): is the agent running on rig {rig_name!r}, and is the "
            "board moving in front of the camera?")
    return views


def _shift_px(det, ids: np.ndarray, corners: np.ndarray) -> float:
    """Median displacement of the corners two detections share (inf if they share none)."""
    common, a, b = np.intersect1d(det.ids, ids, return_indices=True)
    if len(common) == 0:
        return float("inf")
    return float(np.median(np.linalg.norm(det.corners_px[a] - corners[b], axis=1)))
