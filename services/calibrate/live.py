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


def no_frames_message(key: str, waited_s: float, rig_name: str, cam_ids: list[str]) -> str:
    first = cam_ids[0] if cam_ids else "cam0"
    return (f"no frames on {key} in {waited_s:.0f} s: start the camera first, e.g. "
            f"`camera-agent --id {first} --source /dev/video0 --calibration --rig-name {rig_name}` "
            "(--calibration needs no intrinsics), with the same --rig-name and Zenoh flags as this command")


def collect_live_views(zenoh_config, rig_name: str, cam_id: str, spec: BoardSpec, n_views: int,
                       min_corners: int = 8, min_shift_px: float = 15.0, timeout_s: float = 120.0,
                       progress: bool = True, no_frames_s: float = 10.0) -> list[np.ndarray]:
    """Distinct board views (BGR images) from the agent's stream. Gives up after `no_frames_s`
    if no frame at all arrived (no agent), after `timeout_s` if too few views did."""
    from tqdm import tqdm

    key = keys.cam_frame(rig_name, cam_id)
    views: list[np.ndarray] = []
    kept_corners: list[tuple[np.ndarray, np.ndarray]] = []  # (ids, corners) of each kept view
    frames = 0
    t0 = time.monotonic()
    deadline = t0 + timeout_s
    with open_session(zenoh_config) as session:  # (the bar after it: a failed open is one line)
        bar = tqdm(total=n_views, desc=f"board views from {cam_id}", unit="view", disable=not progress)
        sub = subscribe_ring(session, key, capacity=2)
        try:
            while len(views) < n_views and time.monotonic() < deadline:
                sample = recv_timeout(sub, 0.5)
                if sample is None:
                    if frames == 0 and time.monotonic() - t0 > min(no_frames_s, timeout_s):
                        raise LiveCollectionError(no_frames_message(key, time.monotonic() - t0, rig_name,
                                                                    [cam_id]))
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


def collect_live_sets(zenoh_config, rig_name: str, rig, spec: BoardSpec, n_views: int,
                      min_corners: int = 6, min_shift_px: float = 15.0, timeout_s: float = 180.0,
                      tolerance_ms: float = 16.0, no_frames_s: float = 10.0, progress: bool = True
                      ) -> dict[str, list[np.ndarray | None]]:
    """Synchronised board views of every rig camera (`extrinsics --live`): frames paired on
    `t_capture_ns` within `tolerance_ms` as fusion pairs them (`FrameSetSync`, nearest stamp);
    a set is kept when at least two cameras see the board with `min_corners` and it moved since
    the last kept set. Returns images per camera per view (None where a camera had no frame),
    the layout `extrinsics --images` reads."""
    import threading

    from tqdm import tqdm

    from common.sync import FrameSetSync
    from common.transport import subscribe_callback
    from services.calibrate.extrinsics import board_pose

    cam_ids = list(rig.camera_ids)
    sync = FrameSetSync(int(tolerance_ms * 1e6), deadline_ns=200_000_000, max_pending=8)
    sync.set_cameras(cam_ids)
    received = dict.fromkeys(cam_ids, 0)
    lock = threading.Lock()

    def on_frame(cam_id: str):
        def cb(sample) -> None:
            try:
                msg = decode(sample_payload(sample), "frame", key_cam_id=cam_id)
            except MessageError:
                return
            with lock:
                received[cam_id] += 1
            sync.add(cam_id, msg.t_capture_ns, msg, time.monotonic_ns())
        return cb

    views: dict[str, list[np.ndarray | None]] = {c: [] for c in cam_ids}
    last: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    pairs: dict[tuple[str, str], int] = {}
    pnp_px: list[float] = []
    t0 = time.monotonic()
    with open_session(zenoh_config) as session:
        subs = [subscribe_callback(session, keys.cam_frame(rig_name, c), on_frame(c)) for c in cam_ids]
        bar = tqdm(total=n_views, desc="synchronised board views", unit="view", disable=not progress)
        try:
            while len(views[cam_ids[0]]) < n_views:
                now = time.monotonic()
                if now - t0 > timeout_s:
                    break
                with lock:
                    silent = [c for c, n in received.items() if n == 0]
                if silent and now - t0 > min(no_frames_s, timeout_s):
                    raise LiveCollectionError(no_frames_message(
                        ", ".join(keys.cam_frame(rig_name, c) for c in silent), now - t0, rig_name, silent))
                sets = sync.poll(time.monotonic_ns())
                if not sets:
                    time.sleep(0.01)
                    continue
                fs = sets[-1]  # the newest set: stay current, skip what piled up
                images, dets = {}, {}
                for c, msg in fs.items.items():
                    im = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
                    if im is not None:
                        images[c] = im
                        dets[c] = detect_board(im, spec)
                seen = sorted(c for c, d in dets.items() if len(d) >= min_corners)
                if len(seen) < 2:
                    continue
                if any(c in last and _shift_px(dets[c], *last[c]) < min_shift_px for c in seen):
                    continue  # the board has not moved enough since the last kept set
                for c in cam_ids:
                    views[c].append(images.get(c))
                for c in seen:
                    last[c] = (dets[c].ids.copy(), dets[c].corners_px.copy())
                    pose = board_pose(dets[c], rig.cameras[c], spec, min_corners)
                    if pose is not None:
                        pnp_px.append(pose[1])
                for i, a in enumerate(seen):
                    for b in seen[i + 1:]:
                        pairs[(a, b)] = pairs.get((a, b), 0) + 1
                bar.set_postfix_str(" ".join(f"{a}-{b}:{n}" for (a, b), n in sorted(pairs.items()))
                                    + f" pnp {np.median(pnp_px):.2f}px")
                bar.update(1)
        finally:
            for s in subs:
                s.undeclare()
            bar.close()
    n = len(views[cam_ids[0]])
    if n < n_views:
        raise LiveCollectionError(
            f"only {n} of {n_views} synchronised board views seen by >= 2 cameras in {timeout_s:.0f} s "
            f"(frames received: {', '.join(f'{c} {k}' for c, k in received.items())}; pairs "
            f"{dict(pairs) or 'none'}): hold the board where two cameras see it, and move it between views")
    print(f"views per camera pair: {', '.join(f'{a}-{b} {k}' for (a, b), k in sorted(pairs.items()))}; "
          f"median single-view PnP error {np.median(pnp_px):.3f} px")
    return views


def capture_frames(zenoh_config, rig_name: str, cam_id: str, n_frames: int, folder, every_s: float = 0.2,
                   timeout_s: float = 120.0, no_frames_s: float = 10.0, progress: bool = True) -> list:
    """Save `n_frames` frames of a camera's stream, at least `every_s` apart, as
    `folder/frame<k>.png` (the input of `label`, `glove`, `hand --images`)."""
    from pathlib import Path

    from tqdm import tqdm

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    key = keys.cam_frame(rig_name, cam_id)
    paths, frames, last_t = [], 0, -float("inf")
    t0 = time.monotonic()
    with open_session(zenoh_config) as session:
        sub = subscribe_ring(session, key, capacity=2)
        bar = tqdm(total=n_frames, desc=f"frames from {cam_id}", unit="frame", disable=not progress)
        try:
            while len(paths) < n_frames:
                if time.monotonic() - t0 > timeout_s:
                    raise LiveCollectionError(f"only {len(paths)} of {n_frames} frames from {key} in "
                                              f"{timeout_s:.0f} s")
                sample = recv_timeout(sub, 0.5)
                if sample is None:
                    if frames == 0 and time.monotonic() - t0 > no_frames_s:
                        raise LiveCollectionError(no_frames_message(key, time.monotonic() - t0, rig_name,
                                                                    [cam_id]))
                    continue
                try:
                    msg = decode(sample_payload(sample), "frame")
                except MessageError:
                    continue
                frames += 1
                if (msg.t_capture_ns - last_t) * 1e-9 < every_s:
                    continue
                image = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
                if image is None:
                    continue
                path = folder / f"frame{len(paths):04d}.png"
                cv2.imwrite(str(path), image)
                paths.append(path)
                last_t = msg.t_capture_ns
                bar.update(1)
        finally:
            sub.undeclare()
            bar.close()
    return paths
