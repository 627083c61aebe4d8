"""Synthetic handtrack traffic for the recorder's tests and benchmark (no cameras, no fusion).

`SyntheticRig` builds valid protocol messages (common.messages) of a small rig: cameras
around the origin with real extrinsics, a hand moving in front of them, real JPEG frames
(cv2.imencode), features projected from the hand model (palm-marker corners, fingertip
candidates), camera info, the reference pose, a noisy fused pose and fusion status.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from common.camera import CameraModel
from common.geometry import make_transform, transform_points
from common.hand_model import HandModel, load_hand_model, open_hand_pose
from common.kinematics import POINT_RING, forward_kinematics
from common.messages import (
    CameraInfoMsg,
    FeaturesMsg,
    FingertipObs,
    FrameMsg,
    MarkerObs,
    PoseMsg,
    ReferencePoseMsg,
    StatusMsg,
)

WIDTH_PX, HEIGHT_PX = 640, 480


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """cam2world of an OpenCV camera (x right, y down, z forward) at `eye` looking at `target`."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    u = np.asarray(up, float)
    y = -(u - np.dot(u, z) * z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return make_transform(np.stack([x, y, z], axis=1), np.asarray(eye, float))


def make_jpeg(width_px: int = WIDTH_PX, height_px: int = HEIGHT_PX, target_bytes: int = 50_000,
              seed: int = 0, quality: int | None = None) -> tuple[bytes, int]:
    """(a real JPEG of a textured scene, its quality): at `quality`, else the highest quality
    (in steps of 5) that keeps it within `target_bytes`."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height_px, 0:width_px]
    base = (127 + 60 * np.sin(xx / 23.0 + seed) * np.cos(yy / 17.0)).astype(np.float32)
    noise = cv2.GaussianBlur(rng.normal(0, 40, (height_px, width_px)).astype(np.float32), (0, 0), 1.2)
    img = np.clip(base[..., None] + noise[..., None] * np.array([1.0, 0.8, 0.6], np.float32), 0, 255)
    img = img.astype(np.uint8)
    best, q = b"", 95
    for q in ([quality] if quality is not None else range(95, 10, -5)):
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])
        assert ok
        best = buf.tobytes()
        if len(best) <= target_bytes:
            break
    return best, q


class SyntheticRig:
    """Cameras around a hand at the world origin; every message of one capture instant."""

    def __init__(self, n_cams: int = 2, hand: HandModel | None = None, jpeg_bytes: int = 50_000,
                 jpeg_variants: int = 3):
        self.hand = hand or load_hand_model()
        self.cams: list[CameraModel] = []
        for i in range(n_cams):
            a = 2 * math.pi * i / max(n_cams, 1) + 0.3
            eye = np.array([0.6 * math.cos(a), 0.6 * math.sin(a), 0.35])
            self.cams.append(CameraModel.from_intrinsics(
                f"cam{i}", WIDTH_PX, HEIGHT_PX, 600.0, 600.0, 319.5, 239.5,
                dist=(-0.05, 0.01, 0.0, 0.0, 0.0), cam2world=look_at(eye, np.zeros(3))))
        first, quality = make_jpeg(target_bytes=jpeg_bytes, seed=0)
        # distinct images, as a camera's frames are (chunk compression would fold repeated ones)
        self.jpegs = [first] + [make_jpeg(seed=s, quality=quality)[0] for s in range(1, jpeg_variants)]
        self.seq = 0

    def pose_at(self, t_s: float) -> np.ndarray:
        """The reference 26-vector at time t_s: the hand turns slowly and bends its fingers."""
        pose = open_hand_pose((0.4 * math.sin(0.5 * t_s), 0.2, 0.3 * t_s % (2 * math.pi) - math.pi),
                              (0.02 * math.sin(t_s), 0.0, 0.0))
        lim = self.hand.dof_limits_rad
        mid, half = lim.mean(axis=1), 0.4 * (lim[:, 1] - lim[:, 0])
        pose[6:] = mid + half * np.sin(2.0 * t_s + np.arange(20) * 0.3)
        return pose

    def info(self, cam: CameraModel, t_ns: int) -> CameraInfoMsg:
        return CameraInfoMsg.from_camera_model(cam, t_ns, source="synthetic")

    def features(self, cam: CameraModel, pose: np.ndarray, seq: int, t_capture_ns: int) -> FeaturesMsg:
        fk = forward_kinematics(pose, self.hand)
        rings = cam.project_world(fk.points_m[:, POINT_RING, :])
        tips = []
        for f, px in enumerate(rings):
            if np.all(np.isfinite(px)) and cam.in_image(px):
                probs = np.full(5, 0.05)
                probs[f] = 0.8
                tips.append(FingertipObs(px, 40.0 + 5 * f, probs, f if f % 2 == 0 else -1))
        markers = []
        for mid, m in sorted(self.hand.palm_markers.items()):
            s = m.side_m / 2
            corners_marker = np.array([[-s, s, 0.0], [s, s, 0.0], [s, -s, 0.0], [-s, -s, 0.0]])
            corners_world = transform_points(fk.root2parent @ m.marker2root, corners_marker)
            px = cam.project_world(corners_world)
            if np.all(np.isfinite(px)) and np.all(cam.in_image(px)):
                markers.append(MarkerObs(mid, px))
        pts = [t.center_px for t in tips] + [c for m in markers for c in m.corners_px]
        roi = None
        if pts:
            arr = np.array(pts)
            x0, y0 = np.clip(np.floor(arr.min(axis=0) - 20), 0, [WIDTH_PX - 1, HEIGHT_PX - 1]).astype(int)
            x1, y1 = np.clip(np.ceil(arr.max(axis=0) + 20), 0, [WIDTH_PX, HEIGHT_PX]).astype(int)
            if x1 > x0 and y1 > y0:
                roi = (int(x0), int(y0), int(x1 - x0), int(y1 - y0))
        return FeaturesMsg(cam.cam_id, seq, t_capture_ns, t_capture_ns + 3_000_000, WIDTH_PX, HEIGHT_PX,
                           tuple(markers), tuple(tips), roi, ideal=False,
                           timings_ms={"detect": 1.5, "segment": 2.0})

    def frame(self, cam: CameraModel, seq: int, t_capture_ns: int) -> FrameMsg:
        n_cams = max(len(self.cams), 1)
        data = self.jpegs[(seq * n_cams + int(cam.cam_id[3:] or 0)) % len(self.jpegs)]
        return FrameMsg(cam.cam_id, seq, t_capture_ns, t_capture_ns + 4_000_000, WIDTH_PX, HEIGHT_PX, "jpeg",
                        data)

    def reference(self, pose: np.ndarray, t_capture_ns: int) -> ReferencePoseMsg:
        return ReferencePoseMsg(t_capture_ns, t_capture_ns + 500_000, "world", pose, "synthetic")

    def fused(self, pose: np.ndarray, seq: int, t_capture_ns: int, status: str = "tracking") -> PoseMsg:
        noisy = pose.copy()
        noisy[6:] += 0.02 * np.sin(np.arange(20) + seq)
        noisy[6:] = np.clip(noisy[6:], -math.pi, math.pi)
        return PoseMsg.from_pose_vector(
            noisy, t_capture_ns=t_capture_ns, t_publish_ns=t_capture_ns + 20_000_000, mode="type2",
            frame_id="world", seq=seq, status=status, cameras_used=tuple(c.cam_id for c in self.cams),
            hypotheses=120, log_score=-42.0, timings_ms={"hypotheses": 4.0, "score": 9.5})

    def status(self, t_ns: int, poses: int) -> StatusMsg:
        return StatusMsg(t_ns, "fusion", {"poses": poses, "frame_sets": poses},
                         {c.cam_id: "up" for c in self.cams}, {"mode": "type2", "rate_hz": 30.0})


__all__ = ["SyntheticRig", "look_at", "make_jpeg"]
